"""Where a gn fit's time goes: one iteration with and without derivative images, and the presearch.

    python experiments/fit_parts.py            # cornell_fog, 64x64, 16 spp, max_depth 24 (about 1 minute)

Times are medians of 7 calls after compilation (the presearch: one call after a
compiling one).  Prints a markdown table.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jaxvpt  # noqa: E402

F = importlib.import_module("jaxvpt.fit")


def median_time(f, n=7):
    jax.block_until_ready(f(0))
    ts = []
    for i in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f(i + 1))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=F.FIT_DEFAULTS["spp"])
    ap.add_argument("--max-depth", type=int, default=F.FIT_DEFAULTS["max_depth"])
    a = ap.parse_args()
    sc = jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml", width=a.size, height=a.size, spp=a.spp,
                           max_depth=a.max_depth)
    ss, st = float(sc.medium.sigma_s), float(sc.medium.sigma_t)
    theta = jnp.asarray(F.to_theta(F.PARAMS, ss, st), jnp.float32)
    target = jaxvpt.render(sc, key=jax.random.key(5), spp=4 * a.spp)
    problem = F._Problem(scene=sc, target=target, weight=jnp.ones(target.shape), fixed=jnp.asarray([ss, st], jnp.float32),
                         params=F.PARAMS)
    proposal = jnp.asarray(F._proposal(st), jnp.float32)
    full = median_time(lambda i: F._gn_renders(theta, problem, jax.random.key(i), proposal))
    images = median_time(lambda i: F._gn_images(theta, problem, jax.random.key(i), proposal))
    rows = [("gn iteration: two renders with derivative images", full, 1.0),
            ("gn iteration: two renders, images only", images, images / full)]
    for spp in sorted({a.spp, F.PRESEARCH_SPP}, reverse=True):
        coarse = F.eqx.tree_at(lambda p: p.scene, problem, sc.replace(spp=spp))
        args = (coarse, jax.random.split(jax.random.key(1)), proposal)
        F._presearch(F.PARAMS, np.asarray(theta), args)  # compile
        t = time.perf_counter()
        F._presearch(F.PARAMS, np.asarray(theta), args)
        dt = time.perf_counter() - t
        rows.append((f"presearch, 43 renders at {spp} spp", dt, dt / full))
    print(f"cornell_fog {a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}, {jax.devices()[0]}\n")
    print("| part | seconds | vs an iteration with derivatives |\n|---|---|---|")
    for name, t, r in rows:
        print(f"| {name} | {t:.3f} | {r:.2f}x |")


if __name__ == "__main__":
    main()
