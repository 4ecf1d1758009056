"""What the narrowing loop saves: a batch of tracking walks through ``blobs`` as one
full-width loop (``jax.vmap`` of the single-ray walk) against the narrowing loop of
:func:`jaxvpt.scene.media.tracking.walks` down to each ``--min-widths`` lanes, interleaved,
same rays, same numbers.

    python experiments/narrowing_cost.py     # 65536 and 1024 rays (a renderer's block), 9 repeats (~1 min)

Rays start uniformly in the medium box with uniform directions and run 400 mm (or to the
box); prints each walk's steps (cells entered and tentative collisions: median, 99th
percentile, maximum) and the median times, and writes ``--out/narrowing_cost.md``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.scene.media import tracking  # noqa: E402


def rays(m, n: int):
    lo = tuple(float(m.bounds.lo[k]) for k in range(3))
    hi = tuple(float(m.bounds.hi[k]) for k in range(3))
    rng = np.random.default_rng(0)
    o = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return lo, hi, o, d, np.zeros(n, np.float32), np.full(n, 400.0, np.float32), rng.integers(0, 2**32, n,
                                                                                               dtype=np.uint32)


def rows(m, n: int, a) -> list:
    """The table's rows for ``n`` rays: ratio and delta tracking."""
    lo, hi, o, d, t0, t1, seed = rays(m, n)
    args = (m.density, m.majorants(), m.sigma_t, m.sigma_s, lo, hi)
    out = []
    for ratio in (True, False):
        med = tracking.medium(*args)

        def steps(o_, d_, a_, b_, s_, ratio=ratio, med=med):  # one walk's step count
            ray, st = tracking.start(med, tuple(o_), tuple(d_), a_, b_, s_)
            _, k = jax.lax.while_loop(lambda c: ~c[0]["done"],
                                      lambda c: (tracking.step(med, ray, c[0], ratio)[0], c[1] + 1), (st, jnp.int32(0)))
            return k

        k = np.asarray(jax.jit(jax.vmap(steps))(o, d, t0, t1, seed))
        one = lambda o_, d_, a_, b_, s_, ratio=ratio: tracking.walk(*args, tuple(o_), tuple(d_), a_, b_, s_,  # noqa: E731
                                                                     ratio)
        fns = {"full": jax.jit(lambda one=one: jax.vmap(one)(o, d, t0, t1, seed)["weight"])}
        for w in a.min_widths:
            fns[w] = jax.jit(lambda ratio=ratio, w=w: tracking.walks(*args, tuple(o.T), tuple(d.T), t0, t1, seed,
                                                                     ratio, min_width=w)["weight"])
        ref = fns["full"]()
        same = all(bool(jnp.array_equal(ref, f())) for f in fns.values())
        times = {name: [] for name in fns}
        for _ in range(a.repeats):
            for name, f in fns.items():
                t = time.perf_counter()
                jax.block_until_ready(f())
                times[name].append(time.perf_counter() - t)
        med_t = {name: statistics.median(v) for name, v in times.items()}
        cells = " | ".join(f"{1e3 * med_t[w]:.3g} ({med_t['full'] / med_t[w]:.2f}x)" for w in a.min_widths)
        out.append(f"| {n} | {'ratio tracking' if ratio else 'delta tracking'} | {np.median(k):.0f}, "
                   f"{np.percentile(k, 99):.0f}, {k.max()} | {1e3 * med_t['full']:.3g} | {cells} | "
                   f"{'bit for bit' if same else 'NO'} |")
        print(out[-1], flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rays", type=int, nargs="+", default=[65536, 1024])
    p.add_argument("--min-widths", type=int, nargs="+", default=[1024, 256, 64])
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    m = jaxvpt.load_scene("blobs").medium
    widths = " | ".join(f"narrowing to {w} ms" for w in a.min_widths)
    lines = ["# What the narrowing loop saves", "",
             f"Command: `python experiments/narrowing_cost.py {' '.join(sys.argv[1:])}` (commit {head_commit()}); "
             f"walks through `blobs` (uniform starts and directions, 400 mm), medians of {a.repeats} interleaved runs, "
             "2 cores; the speed-ups are against the full-width loop.", "",
             f"| rays | walk | steps: median, 99th percentile, max | full-width loop ms | {widths} | same |",
             "|---|---|---|---|" + "---|" * len(a.min_widths) + "---|"]
    for n in a.rays:
        lines += rows(m, n, a)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "narrowing_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
