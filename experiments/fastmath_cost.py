"""Cost per element of XLA's CPU trigonometry against jaxvpt.fastmath's.

    python experiments/fastmath_cost.py          # 2^20 elements, best of 20 calls each

Prints a markdown table (ns per element) and the largest difference of each
fastmath function from the XLA one on the same inputs, and writes it to
``--out/fastmath_cost.md``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxvpt.numerics import fastmath

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402


def per_element_ns(f, *args, repeats=20):
    g = jax.jit(f)
    g(*args).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        g(*args).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return best / args[0].size * 1e9


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=1 << 20)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    u = jax.random.uniform(jax.random.key(0), (a.n,))
    v = jax.random.uniform(jax.random.key(1), (a.n,)) - 0.5
    rows = [
        ("multiply-add (reference)", lambda x, y: x * y + y, None),
        ("exp (reference)", lambda x, y: jnp.exp(x) + y, None),
        (
            "sin and cos of 2 pi u",
            lambda x, y: jnp.sin(2 * jnp.pi * x) + jnp.cos(2 * jnp.pi * x) + y,
            lambda x, y: sum(fastmath.sincos_turns(x)) + y,
        ),
        ("tan(x), x in [0, 1.5]", lambda x, y: jnp.tan(1.5 * x) + y, lambda x, y: fastmath.tan(1.5 * x) + y),
        ("atan2(y, x)", lambda x, y: jnp.arctan2(y, x) + y, lambda x, y: fastmath.atan2(y, x) + y),
    ]
    lines = [
        "# Is jaxvpt.fastmath's trigonometry worth having over XLA's on the CPU?",
        "",
        f"{a.n} float32 elements, best of 20 calls each, on the same inputs.",
        "",
        f"Command: `python experiments/fastmath_cost.py`; commit {head_commit()}; {platform.machine()}, "
        f"{jax.devices()[0]}, jax {jax.__version__}.",
        "",
        "| function | XLA ns/element | fastmath ns/element | speed-up | max difference |",
        "|---|---|---|---|---|",
    ]
    gains = []
    for name, ref, fast in rows:
        t_ref = per_element_ns(ref, u, v)
        if fast is None:
            lines.append(f"| {name} | {t_ref:.2f} | | | |")
            continue
        t_fast = per_element_ns(fast, u, v)
        diff = float(jnp.max(jnp.abs(jax.jit(ref)(u, v) - jax.jit(fast)(u, v))))
        lines.append(f"| {name} | {t_ref:.2f} | {t_fast:.2f} | {t_ref / t_fast:.1f}x | {diff:.1e} |")
        gains.append((t_ref / t_fast, diff))
    lines += [
        "",
        f"Conclusion: fastmath is {min(g for g, _ in gains):.1f}x to {max(g for g, _ in gains):.1f}x as fast "
        f"as XLA's functions here, differing by at most {max(d for _, d in gains):.1e}.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fastmath_cost.md").write_text(text)


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
