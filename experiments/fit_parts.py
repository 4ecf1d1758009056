"""Where a gn fit's time goes, and how much one render tells it.

    python experiments/fit_parts.py            # cornell_fog, 64x64, 16 spp, max_depth 24 (about 2 minutes)

    python experiments/fit_parts.py --compare  # information per second for each estimator / proposal / roulette / thinning

    python experiments/fit_parts.py --samplers --scene S --renders 256  # the same for gn's sampler and thinning depth

1. Times: one gn iteration with and without derivative images, and gn's
   presearch (two renders per grid point of the 16x16 block-mean problem)
   (medians of 7 calls after compilation; the presearch: one call after a
   compiling one), at the fit's settings (``FIT_DEFAULTS``: thin_depth 6, independent sampler; the freeflight estimator).
2. Information per render: at the truth, the Gauss-Newton step from each of
   ``--renders`` independent renders, with gn's whitening (per-pixel channel
   covariance from 8 other render pairs, box-blurred) and a mean Jacobian from 16
   derivative renders.  The spread of those steps is the error of a fit
   that uses one render; a fit that averages N renders has about
   spread / sqrt(N).  Prints markdown tables.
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
    ap.add_argument("--scene", default="cornell_fog", help="scene of --compare (default cornell_fog)")
    ap.add_argument("--spp", type=int, default=F.FIT_DEFAULTS["spp"])
    ap.add_argument("--max-depth", type=int, default=F.FIT_DEFAULTS["max_depth"])
    ap.add_argument("--renders", type=int, default=64, help="renders for the information measurement (default 64)")
    ap.add_argument("--compare", action="store_true",
                    help="only the information per second of rendering, for each estimator, proposal and roulette")
    ap.add_argument("--samplers", action="store_true",
                    help="only the information per second of gn's renders for each sampler and thinning depth")
    ap.add_argument("--rows", default=None, help="comma-separated indices of the --samplers rows to run (default all)")
    a = ap.parse_args()
    if a.compare or a.samplers:
        return compare(a)
    sc, theta, problem = setup(a, "cornell_fog", thin_depth=F.FIT_DEFAULTS["thin_depth"],
                               sampler=F.FIT_DEFAULTS["sampler"])
    ss, st = float(sc.medium.sigma_s), float(sc.medium.sigma_t)
    proposal = jnp.asarray(F._proposal(st, F.camera_fog_length(sc)), jnp.float32)
    full = median_time(lambda i: F._gn_renders(theta, problem, jax.random.key(i), proposal))
    images = median_time(lambda i: F._gn_images(theta, problem, jax.random.key(i), proposal))
    rows = [("gn iteration: two renders with derivative images", full, 1.0),
            ("gn iteration: two renders, images only", images, images / full)]
    # the presearch: two renders of the 16x16 block-mean problem per grid point (as fit() does)
    tgt, m = np.asarray(problem.target), np.ones(problem.target.shape, np.float32)
    coarse = F._coarse_problem(problem, tgt, m, a.spp)
    args = (coarse, jax.random.split(jax.random.key(1)), jnp.asarray(F._proposal(5 * st), jnp.float32))
    F._presearch(F.PARAMS, np.asarray(theta), args, F._grid_loss)  # compile
    t = time.perf_counter()
    F._presearch(F.PARAMS, np.asarray(theta), args, F._grid_loss)
    dt = time.perf_counter() - t
    rows.append((f"presearch: 43 points x 2 renders, {coarse.scene.width}x{coarse.scene.height} at "
                 f"{coarse.scene.spp} spp, max_depth {coarse.scene.max_depth}", dt, dt / full))
    print(f"cornell_fog {a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}, {sc.estimator}, {jax.devices()[0]}\n")
    print("| part | seconds | vs an iteration with derivatives |\n|---|---|---|")
    for name, t, r in rows:
        print(f"| {name} | {t:.3f} | {r:.2f}x |")
    spread = information(sc, problem, theta, proposal, a.renders)
    one = median_time(lambda i: jaxvpt.render(F._with_sigma(sc, jnp.float32(ss), jnp.float32(st), proposal),
                                              key=jax.random.key(i)))
    print(f"\nOne render ({one:.3f} s): spread of the sigma_s / sigma_t estimate from it, over {a.renders} renders: "
          f"{spread[0]:.2%} / {spread[1]:.2%}.")
    for goal in (0.01, 0.01 / 3):
        n = (max(spread) / goal) ** 2
        print(f"- a standard error of {goal:.2%} needs the mean of about {n:.0f} renders: {n * one:.1f} s of rendering")


SAMPLERS = [  # (estimator, proposal, rr_depth, thin_depth, sampler): gn's renders
    ("freeflight", "mixture", 0, 6, "independent"), ("equiangular", "mixture", 0, 6, "independent"),
    ("equiangular", "mixture", 0, 8, "independent"), ("freeflight+equiangular", "mixture", 0, 6, "independent"),
    ("equiangular", "plain", 0, 6, "independent"),
]
COMPARE = [  # (estimator, proposal, rr_depth, thin_depth)
    ("freeflight", "mixture", 0, 8), ("freeflight", "mixture", 0, 0), ("freeflight", "equal mixture", 0, 0),
    ("freeflight", "plain", 0, 0), ("freeflight", "plain", 8, 0),
    ("seed", "plain", 0, 0), ("transmittance-branch", "plain", 0, 0), ("equiangular", "plain", 0, 0),
    ("freeflight+equiangular", "plain", 0, 0), ("freeflight+equiangular", "mixture", 0, 0),
    ("equiangular", "plain", 0, 8), ("freeflight+equiangular", "mixture", 0, 8),
]


def setup(a, scene_name, **settings):
    """The scene at the fit's settings, theta at its own coefficients (the truth) and a
    gn problem with a 4x-spp target."""
    sc = jaxvpt.load_scene(ROOT / "scenes" / f"{scene_name}.toml", width=a.size, height=a.size, spp=a.spp,
                           max_depth=a.max_depth, **settings)
    ss, st = float(sc.medium.sigma_s), float(sc.medium.sigma_t)
    theta = jnp.asarray(F.to_theta(F.PARAMS, ss, st), jnp.float32)
    target = jaxvpt.render(sc, key=jax.random.key(5), spp=4 * a.spp)
    problem = F._Problem(scene=sc, target=target, weight=jnp.ones(target.shape),
                         fixed=jnp.asarray([ss, st], jnp.float32), params=F.PARAMS)
    return sc, theta, problem


def compare(a):
    """Render-seconds per unit of information for gn's renders under each setting: the
    one-render Gauss-Newton spread (at the truth) and the time of one render give
    the rendering time a 1% standard error needs."""
    print(f"{a.scene} {a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}, {a.renders} renders each, "
          f"{jax.devices()[0]}\n")
    print("| estimator | free-flight proposal | rr_depth | thin_depth | sampler | one render s | one-render spread "
          "sigma_s / sigma_t | rendering for a 1% standard error |\n|---|---|---|---|---|---|---|---|")
    rows = SAMPLERS if a.samplers else [r + ("independent",) for r in COMPARE]
    if a.rows:
        rows = [rows[int(i)] for i in a.rows.split(",")]
    for est, prop, rr, thin, sampler in rows:
        sc, theta, problem = setup(a, a.scene, estimator=est, rr_depth=rr, thin_depth=thin, sampler=sampler)
        ss, st = float(sc.medium.sigma_s), float(sc.medium.sigma_t)
        # "mixture": gn's (thin weight from the camera rays' optical depth); "equal mixture": weight 1/2
        proposal = {"mixture": F._proposal(st, F.camera_fog_length(sc)), "equal mixture": F._proposal(st),
                    "plain": st}[prop]
        proposal = jnp.asarray(proposal, jnp.float32)
        spread = information(sc, problem, theta, proposal, a.renders)
        scene = F._with_sigma(sc, jnp.float32(ss), jnp.float32(st), proposal)
        if a.samplers:  # the fit's own program: two renders vmap-ed over their keys, per render
            one = median_time(lambda i: F._gn_images(theta, problem, jax.random.key(i), proposal).image_a, n=15) / 2
        else:
            one = median_time(lambda i: jaxvpt.render(scene, key=jax.random.key(i)))
        need = (max(spread) / 0.01) ** 2 * one
        print(f"| {est} | {prop} | {rr or 'off'} | {thin or 'off'} | {sampler} | {one:.3f} | {spread[0]:.2%} / {spread[1]:.2%} | {need:.1f} s |",
              flush=True)


def information(sc, problem, theta, proposal, n):
    """Relative spread (sigma_s, sigma_t) of the one-render Gauss-Newton estimate at the truth."""
    ss, st = float(sc.medium.sigma_s), float(sc.medium.sigma_t)
    d = np.mean([F._d_sigma(F._gn_renders(theta, problem, jax.random.key(900 + i), proposal)) for i in range(8)], 0)
    scene = F._with_sigma(sc, jnp.float32(ss), jnp.float32(st), proposal)
    img = lambda k: np.asarray(jaxvpt.render(scene, key=jax.random.key(k)), np.float64)  # noqa: E731
    # gn's whitening: each pixel's 3x3 channel covariance from 8 other render pairs (per path, blurred)
    pairs = [img(2000 + 2 * i) - img(2001 + 2 * i) for i in range(8)]
    cs = sum(0.5 * x[..., :, None] * x[..., None, :] for x in pairs) * sc.spp
    counts = np.full(d.shape[1:3] + (1,), float(sc.spp))
    renders = np.array([img(3000 + i) for i in range(n)])
    mean = renders.mean(0)
    L = F._whitening(cs, np.full(counts.shape, 8.0), counts, np.ones_like(mean), float(mean.mean()), sc.spp)
    J = F.whiten(L, d).reshape(2, -1).T
    R = F.whiten(L, renders - mean).reshape(n, -1)
    steps = -(np.linalg.inv(J.T @ J) @ J.T @ R.T).T / np.array([ss, st])
    return steps.std(0, ddof=1)


if __name__ == "__main__":
    main()
