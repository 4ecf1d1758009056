"""Replica study: what the error bars of ``VolumeConfig.replicas`` cover, at the fit's defaults.

    python experiments/density_replicas.py                     # 2 groups of 3 replicas, 8^3, 64x64 (~20 min)
    python experiments/density_replicas.py --size 32 --depth 8 --groups 2 --replicas 2   # a quick look

The scene, views and targets are ``density_recovery.py``'s (its cached targets are reused);
each group is one ``reconstruct(..., config=VolumeConfig(replicas=R))`` with DensityAdam's
and VolumeConfig's defaults from the best homogeneous fog (``density_recovery.json``'s, or
``--start``), its own key.  Reported: every replica's and every mean's held-out error and
density error; the groups' relative error bars; their calibration for the Monte Carlo noise
(``z = (mean_A - mean_B) / sqrt(se_A^2 + se_B^2)`` per voxel between independent groups,
against Student's t, :func:`expected_z`); and how far the truth lies in error bars (the
fit's bias, which the error bars do not hold).  Writes ``--out/density_replicas.{md,json,png}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
import density_recovery as dr  # noqa: E402
import grid_scenes  # noqa: E402
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.fitting.volume import VolumeConfig, reconstruct  # noqa: E402


def start_density(a) -> float:
    if a.start:
        return a.start
    path = a.out / "density_recovery.json"
    if not path.exists():
        raise SystemExit(f"no {path}: run experiments/density_recovery.py first, or give --start")
    return float(json.loads(path.read_text())["rows"][0]["density"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    dr.scene_flags(p)
    p.add_argument("--grid", type=int, default=8, help="voxels per axis")
    p.add_argument("--groups", type=int, default=2, help="independent replica sets (2 or more: calibration)")
    p.add_argument("--replicas", type=int, default=3, help="replicas per group")
    p.add_argument("--start", type=float, default=None, help="the constant start (default: density_recovery.json's)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    scene = jaxvpt.load_scene("blobs", width=a.size, height=a.size)
    tg, tse = dr.targets(a, scene)
    c = start_density(a)
    start = np.full((a.grid,) * 3, c, np.float32)
    views = [dr.view(*v) for v in dr.VIEWS]
    truth = grid_scenes.grid(shape=start.shape)
    config = VolumeConfig(max_depth=a.depth, rr_depth=a.rr_depth, replicas=a.replicas)
    steps = jaxvpt.DensityAdam().max_steps
    groups, rows = [], []
    for g in range(a.groups):
        each = []

        def keep(info, each=each):
            if info["iteration"] % steps == 0:  # a replica's last iteration: its grid is that replica's result
                each.append(info["values"]["density"])

        t0 = time.perf_counter()
        r = reconstruct(dr.with_density(scene, start), list(tg[:4]), views, config=config, key=jax.random.key(100 + g),
                        callback=keep, progress=True)
        secs = time.perf_counter() - t0
        groups.append(dict(mean=r.density, stderr=r.density_stderr, seconds=secs, each=each))
        for i, rho in enumerate(each + [r.density]):
            err, _ = dr.evaluate(scene, rho, tg, tse, a)
            rows.append(dict(group=g, fit=f"replica {i}" if i < len(each) else f"mean of {len(each)}", **err,
                             density_error=dr.density_error(rho), seconds=secs / a.replicas if i < len(each) else secs))
            print(rows[-1], flush=True)
    both = np.mean([gr["mean"] for gr in groups], axis=0)
    err, _ = dr.evaluate(scene, both, tg, tse, a)
    rows.append(dict(group="all", fit=f"mean of {a.groups * a.replicas}", **err, density_error=dr.density_error(both),
                     seconds=sum(gr["seconds"] for gr in groups)))
    stats = calibration(groups, truth)
    write(a, c, rows, stats, groups, truth)


def expected_z(ra: int, rb: int) -> dict:
    """What calibrated error bars give: with the replicas' noise Gaussian and alike in both
    groups, ``z`` follows Student's t with ``ra + rb - 2`` degrees of freedom (the error bars
    are estimated from the replicas), so its RMS is ``sqrt(nu / (nu - 2))``, not 1."""
    from scipy import stats

    nu = ra + rb - 2
    return dict(z_dof=nu, z_rms_expected=float(np.sqrt(nu / (nu - 2))) if nu > 2 else float("inf"),
                z_abs_over_3_expected=float(2 * stats.t.sf(3.0, nu)))


def calibration(groups, truth) -> dict:
    """The error bars' size and calibration between the first two groups, and the truth's distance in error bars."""
    rel = [gr["stderr"] / gr["mean"] for gr in groups]
    out = dict(relative_stderr_median=[float(np.median(r)) for r in rel],
               relative_stderr_p90=[float(np.percentile(r, 90)) for r in rel])
    if len(groups) >= 2:
        a, b = groups[0], groups[1]
        z = (a["mean"] - b["mean"]) / np.sqrt(a["stderr"] ** 2 + b["stderr"] ** 2)
        out.update(z_rms=float(np.sqrt(np.mean(z ** 2))), z_abs_over_3=float(np.mean(np.abs(z) > 3)),
                   voxels=int(z.size), **expected_z(len(a["each"]), len(b["each"])))
    bias = [np.abs(gr["mean"] - truth) / gr["stderr"] for gr in groups]
    out.update(truth_within_2_stderr=[float(np.mean(x < 2)) for x in bias],
               truth_distance_median=[float(np.median(x)) for x in bias])
    return out


def write(a, c, rows, stats, groups, truth):
    cmd = "python experiments/density_replicas.py " + " ".join(sys.argv[1:])
    head = (f"# Replica error bars of a density fit\n\n`{cmd}` at {head_commit()}: blobs, {a.size}x{a.size}, depth "
            f"{a.depth} (roulette after {a.rr_depth}), density_recovery.py's 4 views and targets ({a.target_spp} spp); "
            f"{a.groups} groups of {a.replicas} replicas (`VolumeConfig(replicas={a.replicas})`, its other settings "
            f"and DensityAdam's the defaults), a {a.grid}^3 grid from the constant {c:.4g}; errors as in "
            f"density_recovery.md ({a.eval_spp} spp, both images' noise removed).\n\n")
    table = ["| group | fit | held-out error (fog pixels) | fitted view 0 error | density rel. L2 error | wall s |",
             "|---|---|---|---|---|---|"]
    table += [f"| {r['group']} | {r['fit']} | {r['held_out']:.4f} ({r['held_out_fog']:.4f}) | {r['fitted']:.4f} | "
              f"{r['density_error']:.3f} | {r['seconds']:.0f} |" for r in rows]
    s = stats
    lines = ["", f"Relative error bars of each group's mean (stderr / density over the voxels): median "
             f"{', '.join(f'{v:.3g}' for v in s['relative_stderr_median'])}, 90th percentile "
             f"{', '.join(f'{v:.3g}' for v in s['relative_stderr_p90'])}."]
    if "z_rms" in s:
        lines.append(f"Calibration between groups 0 and 1 over {s['voxels']} voxels, `z = (mean_0 - mean_1) / "
                     f"sqrt(se_0^2 + se_1^2)`: RMS {s['z_rms']:.3f}, |z| > 3 in {100 * s['z_abs_over_3']:.1f}% of the "
                     f"voxels; error bars that hold the Monte Carlo noise give {s['z_rms_expected']:.3f} and "
                     f"{100 * s['z_abs_over_3_expected']:.1f}% (Student's t with {s['z_dof']} degrees of freedom: "
                     "the error bars are estimated from the replicas; the voxels are not independent).")
    lines.append(f"The truth (at the voxel centres) lies within 2 error bars of the mean in "
                 f"{', '.join(f'{100 * v:.0f}%' for v in s['truth_within_2_stderr'])} of the voxels (median distance "
                 f"{', '.join(f'{v:.1f}' for v in s['truth_distance_median'])} error bars): the fit's bias, which "
                 "replicas do not measure.")
    (a.out / "density_replicas.md").write_text(head + "\n".join(table) + "\n" + "\n".join(lines) + "\n")
    (a.out / "density_replicas.json").write_text(json.dumps(dict(command=cmd, commit=head_commit(), start=c,
                                                                 rows=rows, stats=stats), indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = min(int(300.0 / 558.2 * a.grid), a.grid - 1)  # the slice z = 300 mm, as in density_recovery.png
    panels = [("truth", truth[k], "magma", (0, 1)), ("group 0: mean", groups[0]["mean"][k], "magma", (0, 1)),
              ("its error bar / density", (groups[0]["stderr"] / groups[0]["mean"])[k], "viridis", (0, None)),
              ("(mean - truth) / error bar", ((groups[0]["mean"] - truth) / groups[0]["stderr"])[k], "RdBu_r", None)]
    fig, ax = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.2))
    for axis, (name, img, cmap, lim) in zip(ax, panels):
        if lim is None:
            m = float(np.max(np.abs(img)))
            lim = (-m, m)
        im = axis.imshow(img, origin="lower", cmap=cmap, vmin=lim[0], vmax=lim[1])
        axis.set_title(name, fontsize=8)
        axis.axis("off")
        fig.colorbar(im, ax=axis, fraction=0.046)
    fig.tight_layout()
    fig.savefig(a.out / "density_replicas.png", dpi=110)
    print((a.out / "density_replicas.md").read_text())


if __name__ == "__main__":
    main()
