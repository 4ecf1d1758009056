"""Cost per element of XLA's CPU trigonometry against jaxvpt.fastmath's.

    python experiments/fastmath_cost.py          # 2^20 elements, best of 20 calls each

Prints a markdown table (ns per element) and the largest difference of each
fastmath function from the XLA one on the same inputs.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxvpt import fastmath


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
    a = p.parse_args(argv)
    u = jax.random.uniform(jax.random.key(0), (a.n,))
    v = jax.random.uniform(jax.random.key(1), (a.n,)) - 0.5
    rows = [
        ("multiply-add (reference)", lambda x, y: x * y + y, None),
        ("exp (reference)", lambda x, y: jnp.exp(x) + y, None),
        ("sin and cos of 2 pi u", lambda x, y: jnp.sin(2 * jnp.pi * x) + jnp.cos(2 * jnp.pi * x) + y,
         lambda x, y: sum(fastmath.sincos_turns(x)) + y),
        ("tan(x), x in [0, 1.5]", lambda x, y: jnp.tan(1.5 * x) + y, lambda x, y: fastmath.tan(1.5 * x) + y),
        ("atan2(y, x)", lambda x, y: jnp.arctan2(y, x) + y, lambda x, y: fastmath.atan2(y, x) + y),
    ]
    print(f"{a.n} float32 elements, best of 20 calls, {jax.devices()[0]}\n")
    print("| function | XLA ns/element | fastmath ns/element | speed-up | max difference |")
    print("|---|---|---|---|---|")
    for name, ref, fast in rows:
        t_ref = per_element_ns(ref, u, v)
        if fast is None:
            print(f"| {name} | {t_ref:.2f} | | | |")
            continue
        t_fast = per_element_ns(fast, u, v)
        diff = float(jnp.max(jnp.abs(jax.jit(ref)(u, v) - jax.jit(fast)(u, v))))
        print(f"| {name} | {t_ref:.2f} | {t_fast:.2f} | {t_ref / t_fast:.1f}x | {diff:.1e} |")


if __name__ == "__main__":
    main()
