"""Which path walk traces the fit's renders (image and sigma derivatives) fastest?

    python experiments/walks.py                  # 64x64, 8 spp (one fit step's two renders), ~4 min
    python experiments/walks.py --repeats 3 --depths 24

The fit renders its image and the image's sigma derivatives in one pass
(``jaxvpt.render_derivatives``, equiangular NEE with the fit's frozen
proposal).  Three walks trace the same paths with the same key
(``jaxvpt.wavefront``): the fixed-length scan over every lane, the compacting
walk as scans (which reverse mode can differentiate) and the compacting walk
as loops over the live paths (forward mode only, what the derivatives use);
and with one thinning depth (``--thin``), the narrowing scans (one compiled
bounce per level) and the single-body batched walk (``trace_batched``).
Each row: one program, compiled once; then, per depth, ``--repeats`` rounds
that run every row's walk over all of the render's paths once (interleaved,
so the ratios compare); the median per row.  Writes ``--out/walks.{json,md}``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import platform
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

WALKS = ("scan", "compacted-scans", "compacted-loops")
THINNED = ("thinned-narrowing", "thinned-batched")  # one thinning depth (--thin), without roulette


def _walk_fn(scene, walk: str):
    import jax
    import jax.numpy as jnp

    from jaxvpt import walks
    from jaxvpt.rendering.accumulate import chunk_paths, path_seeds

    def run(key):
        seeds = path_seeds(scene, key)
        p, _, _, o, d = chunk_paths(scene, seeds, jnp.uint32(0))
        if walk in ("scan", "thinned-narrowing"):
            g = walks.scan.trace_scan(scene, o, d, seeds[1:], p, derivatives=True)
        elif walk == "thinned-batched":
            g = walks.batched.trace_batched(scene, o, d, seeds[1:], p, derivatives=True)
        else:
            g = walks.compacted.trace_compacted(
                scene, o, d, seeds[1:], p, derivatives=True, reversible=walk == "compacted-scans"
            )
        return jax.tree.map(jnp.sum, g)

    return jax.jit(run)


def compiled_row(base, walk, rr, depth, thin=0):
    """One row's program, compiled (and run once), with its compile seconds."""
    import jax

    scene = base.replace(max_depth=depth, rr_depth=rr, thin_depth=thin, thin_levels=1 if thin else 0)
    t0 = time.perf_counter()
    exe = _walk_fn(scene, walk).lower(jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(exe(jax.random.key(1)))
    return exe, dict(walk=walk, rr_depth=rr, max_depth=depth, thin_depth=thin, compile_s=compile_s)


def timed_rounds(exes, repeats):
    """Median seconds per program over ``repeats`` rounds that run every program once
    (interleaved, so a change of the machine's speed hits every row alike)."""
    import jax

    times = [[] for _ in exes]
    for i in range(repeats):
        for t, exe in zip(times, exes):
            t0 = time.perf_counter()
            jax.block_until_ready(exe(jax.random.key(2 + i)))
            t.append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--depths", default="24,64")
    ap.add_argument("--thin", type=int, default=6, help="the thinned walks' one thinning depth")
    ap.add_argument("--out", default=str(HERE / "results"))
    a = ap.parse_args()

    import equinox as eqx
    import jax

    import jaxvpt
    from jaxvpt.fitting.problem import Proposal, camera_fog_length

    base = jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml").replace(
        width=a.size, height=a.size, spp=a.spp, estimator="equiangular", sampler="independent"
    )
    base = base.replace(chunk=a.size * a.size * a.spp)  # one chunk: the walk over all paths
    st = base.medium.sigma_t
    base = eqx.tree_at(
        lambda s: s.medium.sigma_sample, base, Proposal()(st, camera_fog_length(base)), is_leaf=lambda x: x is None
    )
    rows = []
    for depth in (int(x) for x in a.depths.split(",")):
        exes, part = [], []
        for rr, walk, thin in [(rr, w, 0) for rr in (0, 4) for w in WALKS] + [(0, w, a.thin) for w in THINNED]:
            exe, r = compiled_row(base, walk, rr, depth, thin)
            exes.append(exe)
            part.append(r)
        for r, run_s in zip(part, timed_rounds(exes, a.repeats)):
            r["run_s"] = run_s
            print(
                f"{r['walk']:17s} rr_depth {r['rr_depth']}  thin_depth {r['thin_depth']}  max_depth {depth:3d}: "
                f"compile {r['compile_s']:5.1f} s, run {run_s:.3f} s",
                flush=True,
            )
        rows += part
    commit = head_commit()
    meta = dict(
        command="python experiments/walks.py " + " ".join(sys.argv[1:]),
        commit=commit,
        machine=f"{platform.machine()}, {jax.device_count()} {jax.default_backend()} device(s)",
        jax=importlib.metadata.version("jax"),
        size=a.size,
        spp=a.spp,
    )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "walks.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    (out / "walks.md").write_text(markdown(meta, rows))
    print(f"wrote {out / 'walks.md'}")


def markdown(meta, rows) -> str:
    scan = {(r["rr_depth"], r["max_depth"]): r["run_s"] for r in rows if r["walk"] == "scan"}
    lines = [
        "# Which walk traces the fit's renders fastest?",
        "",
        f"One fit step's renders: cornell_fog at {meta['size']}x{meta['size']}, {meta['spp']} spp, equiangular "
        "NEE with the fit's frozen proposal, image and sigma derivatives in one pass, all paths in one chunk.",
        "",
        f"Command: `{meta['command'].strip()}`; commit {meta['commit']}; {meta['machine']}, jax {meta['jax']}.",
        "",
        "| walk | rr_depth | thin_depth (once) | max_depth | compile s | run s | run / scan's |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = r["run_s"] / scan[(r["rr_depth"], r["max_depth"])]
        lines.append(
            f"| {r['walk']} | {r['rr_depth']} | {r.get('thin_depth', 0)} | {r['max_depth']} | {r['compile_s']:.1f} "
            f"| {r['run_s']:.3f} "
            f"| {ratio:.2f} |"
        )
    best = min(rows, key=lambda r: r["run_s"])
    lines += [
        "",
        "Conclusion: the fastest row is "
        f"`{best['walk']}` with rr_depth {best['rr_depth']}, max_depth {best['max_depth']} "
        f"({best['run_s']:.3f} s).  Compared with the scan at the same settings, see the last column.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
