"""Recovery study: a density grid reconstructed from 4 views, checked on a 5th held out.

    python experiments/density_recovery.py                       # 64x64, 8^3 and 16^3 grids (~35 min)
    python experiments/density_recovery.py --size 32 --depth 8 --steps 40 --fits 8:0   # a quick look

The truth is ``grid_scenes.py``'s smooth field (two blobs over a thin floor layer) on a
32^3 grid over the room, finer than any fitted one; targets are rendered at depth
``--depth`` with ``--target-spp`` from 4 views outside the room's open side and a 5th,
held out (cached in ``--out``).  The study first finds the best homogeneous fog (the
constant density that minimises the fitted views' loss, :func:`best_constant`), then fits
each grid from that constant, and reports for both: a fitted view's and the held-out
view's relative RMS error with both images' Monte Carlo noise removed
(``sqrt(mean (I - T)^2 - se_I^2 - se_T^2) / mean T``, ``I`` at ``--eval-spp``), the
density's relative L2 error against the truth at the grid's voxel centres, the wall time
and the peak memory (``ru_maxrss``).  Writes ``--out/density_recovery.{md,json,png}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import resource
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
import grid_scenes  # noqa: E402
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.fitting.checks import relative_weights  # noqa: E402
from jaxvpt.fitting.volume import DensityAdam, VolumeConfig, reconstruct  # noqa: E402
from jaxvpt.fitting.volume.views import view_cameras  # noqa: E402

CENTRE, RADIUS = np.array([278.0, 273.0, 280.0]), 1180.0
# (azimuth, elevation) in degrees about the room's centre, from in front of its open side (z < 0)
VIEWS = ((-20.0, 5.0), (-7.0, -6.0), (7.0, 8.0), (20.0, -4.0))
HELD_OUT = (0.0, 2.0)


def view(az: float, el: float) -> dict:
    a, e = math.radians(az), math.radians(el)
    eye = CENTRE + RADIUS * np.array([math.sin(a) * math.cos(e), math.sin(e), -math.cos(a) * math.cos(e)])
    return {"eye": eye.round(3).tolist(), "look_at": CENTRE.tolist()}


def with_density(scene, rho):
    return dataclasses.replace(scene, medium=dataclasses.replace(scene.medium, density=jnp.asarray(rho, jnp.float32)))


def views_toml() -> str:
    rows = []
    for az, el in VIEWS:
        v = view(az, el)
        rows.append(f"[[view]]  # azimuth {az:g}, elevation {el:g} degrees\neye = {v['eye']}\n"
                    f"look_at = {v['look_at']}\n")
    return "\n".join(rows)


def render_stats(scene, camera, spp, key):
    s = dataclasses.replace(scene, camera=camera)
    st = jaxvpt.render_stats(s, key=key, spp=spp)
    return np.asarray(st.mean), np.asarray(st.stderr)


def targets(a, scene):
    """The 5 views' images and standard errors (4 fitted, the held-out last), cached."""
    path = a.out / f"density_recovery_targets_{a.size}_{a.depth}_{a.target_spp}.npz"
    if path.exists():
        z = np.load(path)
        return z["mean"], z["stderr"]
    truth = with_density(scene, grid_scenes.grid(32)).replace(max_depth=a.depth, rr_depth=a.rr_depth)
    cams = view_cameras(scene, [view(*v) for v in VIEWS + (HELD_OUT,)], a.size, a.size)
    out = [render_stats(truth, c, a.target_spp, jax.random.key(1000 + i)) for i, c in enumerate(cams)]
    mean, se = np.stack([m for m, _ in out]), np.stack([s for _, s in out])
    np.savez(path, mean=mean, stderr=se)
    return mean, se


def rms_error(img, se, t, t_se, keep):
    """RMS of ``img - t`` over the pixels ``keep``, both images' noise removed, over the mean of ``t``."""
    mse = np.mean(((img - t) ** 2 - se ** 2 - t_se ** 2)[keep])
    return float(math.sqrt(max(mse, 0.0)) / t[keep].mean())


def evaluate(scene, rho, tg, tse, a):
    """``({"fitted": ..., "held_out": ..., "held_out_fog": ...}, [view 0's render, the held-out
    one])``: relative RMS errors with both images' noise removed (``_fog``: without the pixels
    that see the light, whose target exceeds 1 and which hold most of the sum of squares)."""
    cams = view_cameras(scene, [view(*VIEWS[0]), view(*HELD_OUT)], a.size, a.size)
    s = with_density(scene, rho).replace(max_depth=a.depth, rr_depth=a.rr_depth)
    errs, imgs = {}, []
    for name, cam, t, t_se in zip(("fitted", "held_out"), cams, (tg[0], tg[4]), (tse[0], tse[4])):
        img, se = render_stats(s, cam, a.eval_spp, jax.random.key(77))
        errs[name] = rms_error(img, se, t, t_se, np.ones(t.shape, bool))
        errs[name + "_fog"] = rms_error(img, se, t, t_se, np.broadcast_to(t.mean(-1, keepdims=True) < 1.0, t.shape))
        imgs.append(img)
    return errs, imgs


def density_error(rho):
    truth = grid_scenes.grid(shape=rho.shape)
    return float(np.linalg.norm(rho - truth) / np.linalg.norm(truth))


def best_constant(scene, tg, tse, a):
    """The constant density that minimises the fitted views' loss (the fit's relative weights,
    both images' noise removed, the same keys for every constant), from ``--constants``
    constants spaced evenly in log density and a parabola through the lowest three:
    ``(density, [(constant, loss), ...])``.  (The loss is nearly flat in the constant, so an
    optimiser's iterate ends anywhere near the minimum; the held-out error is not flat.)"""
    cams = view_cameras(scene, [view(*v) for v in VIEWS], a.size, a.size)
    keep = np.ones(tg.shape[1:], bool)
    weights = [relative_weights(t, keep, VolumeConfig().relative_floor)[0] ** 2 for t in tg[:4]]
    cs = np.geomspace(0.01, 0.16, a.constants)
    losses = []
    for c in cs:
        s = with_density(scene, np.full((1, 1, 1), c, np.float32)).replace(max_depth=a.depth, rr_depth=a.rr_depth)
        terms = []
        for i, cam in enumerate(cams):
            img, se = render_stats(s, cam, a.eval_spp, jax.random.key(300 + i))
            terms.append(np.sum(weights[i] * ((img - tg[i]) ** 2 - se ** 2 - tse[i] ** 2)) / keep.sum())
        losses.append(float(np.mean(terms)))
        print(f"constant {c:.4f}: loss {losses[-1]:.5f}", flush=True)
    i = int(np.clip(np.argmin(losses), 1, len(cs) - 2))
    x, y = np.log(cs[i - 1:i + 2]), np.asarray(losses[i - 1:i + 2])
    curve = np.polyfit(x, y, 2)
    best = -curve[1] / (2 * curve[0]) if curve[0] > 0 else x[np.argmin(y)]
    return float(np.exp(np.clip(best, x[0], x[-1]))), [(float(c), v) for c, v in zip(cs, losses)]


def fit_one(scene, tg, start, a, steps, lr, smoothness, key, levels=0):
    t = time.perf_counter()
    r = reconstruct(with_density(scene, start), list(tg[:4]), [view(*v) for v in VIEWS],
                    solver=DensityAdam(learning_rate=lr, smoothness=smoothness, max_steps=steps, coarse_levels=levels),
                    config=VolumeConfig(spp=a.spp, rr_depth=a.rr_depth, max_depth=a.depth), key=key, progress=True)
    return r, time.perf_counter() - t


def end_to_end(a, tg, c):
    """``jaxvpt fit`` of the 4 views from a constant 16^3 start with DensityAdam's defaults, each in
    a fresh process with an empty compilation cache (cold) and then again (warm), ``--e2e-steps``
    iterations."""
    import tempfile

    from bench import timed_command

    from jaxvpt.io import files as io

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        names = []
        for i in range(4):
            io.write_exr(tmp / f"v{i}.exr", tg[i])
            names.append(str(tmp / f"v{i}.exr"))
        np.save(tmp / "start.npy", np.full((16, 16, 16), c, np.float32))
        text = (HERE.parent / "scenes" / "blobs.toml").read_text()
        (tmp / "scene.toml").write_text(text.replace('density = "blobs.npy"', 'density = "start.npy"')
                                        .replace("max_depth = 8", f"max_depth = {a.depth}"))
        (tmp / "views.toml").write_text(views_toml())
        env = {**os.environ, "JAXVPT_CACHE_DIR": str(tmp / "cache")}
        cmd = ["jaxvpt", "fit", *names, "--scene", str(tmp / "scene.toml"), "--views", str(tmp / "views.toml"),
               "--max-steps", str(a.e2e_steps), "--spp", str(a.spp), "--out-density", str(tmp / "fitted.npy"),
               "--json", str(tmp / "fit.json"), "--no-progress"]
        for state in ("cold", "warm"):
            wall, rss, _ = timed_command(cmd, env)
            first = json.loads((tmp / "fit.json").read_text())["compile_s"]
            rows.append(dict(cache=state, steps=a.e2e_steps, wall_s=wall, first_iteration_s=first, peak_rss_mb=rss))
            print(rows[-1], flush=True)
    return rows


def scene_flags(p) -> None:
    """The image size, depth and spp flags that this study and density_replicas.py share."""
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--depth", type=int, default=64)
    p.add_argument("--rr-depth", type=int, default=3)
    p.add_argument("--target-spp", type=int, default=256)
    p.add_argument("--eval-spp", type=int, default=256)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    scene_flags(p)
    p.add_argument("--spp", type=int, default=8, help="the fit's spp per render (2 renders per view and step)")
    p.add_argument("--fits", nargs="+", default=["8:0:1", "16:0:2"],
                   help="grid fits as VOXELS:SMOOTHNESS[:LEVELS] (voxels per axis, the prior's weight, coarse-to-fine "
                        "levels)")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--constants", type=int, default=13, help="constant densities scanned for the best homogeneous fog")
    p.add_argument("--lr", type=float, default=DensityAdam().learning_rate)
    p.add_argument("--e2e-steps", type=int, default=20, help="iterations of the command-line runs (0: none)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "density_recovery_views.toml").write_text(views_toml())  # the 4 fitted views, for jaxvpt fit --views
    scene = jaxvpt.load_scene("blobs", width=a.size, height=a.size)
    t0 = time.perf_counter()
    tg, tse = targets(a, scene)
    print(f"targets: {time.perf_counter() - t0:.0f} s", flush=True)
    rows, images = [], {"target": (tg[0], tg[4], grid_scenes.grid(32))}
    t0 = time.perf_counter()
    c, scan = best_constant(scene, tg, tse, a)
    ht = time.perf_counter() - t0
    h_err, imgs = evaluate(scene, np.full((1, 1, 1), c, np.float32), tg, tse, a)
    images["homogeneous"] = (*imgs, np.full((16, 16, 16), c, np.float32))
    rows.append(dict(fit="homogeneous (best constant)", grid=1, smoothness=0.0, steps=f"scan of {len(scan)}", **h_err,
                     density=c, scan=scan, density_error=density_error(np.full((16, 16, 16), c, np.float32)),
                     seconds=ht, compile_s=0.0, peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))
    print(rows[-1], flush=True)
    for spec in a.fits:
        n, sm, levels = (list(map(float, spec.split(":"))) + [0])[:3]
        n, levels = int(n), int(levels)
        start = np.full((n, n, n), c, np.float32)
        r, secs = fit_one(scene, tg, start, a, a.steps, a.lr, sm, jax.random.key(6), levels)
        err, imgs = evaluate(scene, r.density, tg, tse, a)
        name = f"{n}^3" + (f" from {n >> levels}^3" if levels else "") + (f", smoothness {sm:g}" if sm else "")
        images[name] = (*imgs, r.density)
        rows.append(dict(fit=f"grid {name}", grid=n, smoothness=sm, coarse_levels=levels, steps=r.iterations, **err,
                         held_out_vs_homogeneous=err["held_out"] / h_err["held_out"] if h_err["held_out"] else math.nan,
                         fog_vs_homogeneous=err["held_out_fog"] / h_err["held_out_fog"],
                         density_error=density_error(r.density),
                         start_density_error=density_error(start), seconds=secs, compile_s=r.compile_s,
                         peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                         loss=r.history["loss"]))
        np.save(a.out / f"density_recovery_{n}_{sm:g}_{levels}.npy", r.density)
        print({k: v for k, v in rows[-1].items() if k != "loss"}, flush=True)
    e2e = end_to_end(a, tg, c) if a.e2e_steps else []
    write(a, rows, images, e2e)


def write(a, rows, images, e2e):
    cmd = "python experiments/density_recovery.py " + " ".join(sys.argv[1:])
    head = (f"# Density-grid recovery from 4 views\n\n`{cmd}` at {head_commit()}: blobs, {a.size}x{a.size}, "
            f"depth {a.depth} (Russian roulette after {a.rr_depth}), targets {a.target_spp} spp from a 32^3 truth; "
            f"the fit {a.spp} + {4 * a.spp} spp per view and step; errors at {a.eval_spp} spp with both images' "
            f"noise removed, relative to the target's mean, over all pixels and over the fog's (the pixels that "
            f"see the light, whose target exceeds 1, left out). The homogeneous fog is the constant density with the "
            f"lowest loss on the 4 fitted views among {a.constants} from 0.01 to 0.16 (a parabola through the lowest "
            f"three in log density); each grid fit starts from it.\n\n")
    table = ["| fit | smoothness | steps | fitted view 0: error (fog pixels) | held-out: error (fog pixels) | "
             "held-out vs homogeneous (fog pixels) | density rel. L2 error (start) | wall s | first iteration s | "
             "peak RSS MB |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['fit']} | {r['smoothness']:g} | {r['steps']} | {r['fitted']:.4f} ({r['fitted_fog']:.4f}) | "
                     f"{r['held_out']:.4f} ({r['held_out_fog']:.4f}) | "
                     f"{r.get('held_out_vs_homogeneous', 1.0):.2f} ({r.get('fog_vs_homogeneous', 1.0):.2f}) | "
                     f"{r['density_error']:.3f} "
                     f"({r.get('start_density_error', r['density_error']):.3f}) | {r['seconds']:.0f} | "
                     f"{r['compile_s']:.0f} | {r['peak_mb']:.0f} |")
    if e2e:
        table += ["", f"`jaxvpt fit` of the 4 views at {a.size}x{a.size} from a constant 16^3 start with "
                  f"DensityAdam's defaults ({DensityAdam().coarse_levels} coarse levels, learning rate "
                  f"{DensityAdam().learning_rate:g}), each in a fresh "
                  "process (wall from process start to the grid written; compilation cache empty for 'cold', "
                  "filled by the run before for 'warm'):", "",
                  "| cache | iterations | wall s | first iteration s | peak RSS MB |",
                  "|---|---|---|---|---|"]
        table += [f"| {r['cache']} | {r['steps']} | {r['wall_s']:.1f} | {r['first_iteration_s']:.1f} | "
                  f"{r['peak_rss_mb'] or 0:.0f} |" for r in e2e]
    (a.out / "density_recovery.md").write_text(head + "\n".join(table) + "\n")
    (a.out / "density_recovery.json").write_text(json.dumps(dict(command=cmd, commit=head_commit(), rows=rows,
                                                                 end_to_end=e2e), indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, len(images), figsize=(2.6 * len(images), 8.0), squeeze=False)
    scale = np.percentile(images["target"][1], 99)
    for col, (name, (fitted, held, rho)) in enumerate(images.items()):
        for row, img in enumerate((fitted, held)):
            ax[row, col].imshow(np.clip(img / scale, 0, 1) ** (1 / 2.2))
        k = min(int(300.0 / 558.2 * rho.shape[0]), rho.shape[0] - 1)  # the slice z = 300 mm, between the blobs
        ax[2, col].imshow(rho[k], origin="lower", vmin=0, vmax=1.0, cmap="magma")
        ax[0, col].set_title(name, fontsize=8)
        for row in range(3):
            ax[row, col].axis("off")
    for row, label in enumerate(("fitted view 0", "held-out view", "density at z = 300 mm")):
        ax[row, 0].text(-0.08, 0.5, label, transform=ax[row, 0].transAxes, rotation=90, va="center", ha="right",
                        fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out / "density_recovery.png", dpi=110)
    print((a.out / "density_recovery.md").read_text())


if __name__ == "__main__":
    main()
