"""Is height fog recovered: sigma_s, sigma_t and the scale height, and what would a homogeneous fit have said?

    python experiments/fit_height_fog.py                       # 64x64 targets, ~30 min on 2 cores
    python experiments/fit_height_fog.py --size 32 --heights 250

Targets: ``height_fog`` (sigma_t 1.5e-3, sigma_s 1.2e-3 per mm at the floor) at each scale
height of ``--heights``, ``--size`` square, 4096 spp, max_depth 64, free flight, a key of its
own (cached under ``--out/fit_targets/``).  Each is fitted with ``height_fog``'s structure
(sigma_s, sigma_t, scale_height; default settings) from two starts, sigma 2x and the scale
height 2.5x too large, and sigma 0.5x and the scale height 0.4x, and once with the
homogeneous ``cornell_fog`` (sigma_s, sigma_t) from sigma 2x.  Reports each value's error,
error / reported error, the correlations with the scale height, the misfit and whether the
fit warned.  Writes ``--out/fit_height_fog.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.io import files  # noqa: E402

SIGMA = {"sigma_s": 1.2e-3, "sigma_t": 1.5e-3}
STARTS = {"2x dense, H 2.5x": (2.0, 2.5), "0.5x thin, H 0.4x": (0.5, 0.4)}
PARAMS = ("sigma_s", "sigma_t", "scale_height")


def target(size: int, H: float, key: int, out: Path) -> np.ndarray:
    path = out / "fit_targets" / f"height_fog_H{H:g}_{size}x{size}_spp4096_d64.exr"
    if path.exists():
        return files.read_exr(path)
    scene = jaxvpt.load_scene("height_fog", width=size, height=size, max_depth=64)
    scene = eqx.tree_at(lambda s: s.medium.scale_height, scene, jnp.float32(H))
    img = np.asarray(jaxvpt.render(scene, key=jax.random.key(key), spp=4096, estimator="freeflight"))
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_exr(path, img)
    return img


def row(r, truth: dict, case: str, start: str, wall: float) -> dict:
    err = {p: r.values[p] / truth[p] - 1 for p in r.params}
    z = {p: (r.values[p] - truth[p]) / r.total_stderr[p] for p in r.params}
    labels = list(r.labels)
    n = len(labels)
    corr = {f"{labels[i]}/{labels[j]}": r.correlation[i][j] for i in range(n) for j in range(i + 1, n)
            if "scale_height" in (labels[i], labels[j])}
    return dict(case=case, start=start, values=r.values, error=err, z=z, correlation=corr, misfit=r.misfit,
                misfit_sd=r.misfit_sd, warned=any("does not explain" in w for w in r.warnings),
                iterations=r.iterations, result=r.result, wall_s=wall)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--heights", default="100,250,500,1000", help="scale heights of the targets (mm)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    commit = head_commit()
    height, homogeneous = jaxvpt.load_scene("height_fog"), jaxvpt.load_scene("cornell_fog")
    rows = []
    for i, H in enumerate(float(x) for x in a.heights.split(",")):
        tgt, truth = target(a.size, H, 40 + i, a.out), SIGMA | {"scale_height": H}
        for name, (fs, fh) in STARTS.items():
            t0 = time.perf_counter()
            r = jaxvpt.fit(height, tgt, params=PARAMS, init={k: v * fs for k, v in SIGMA.items()} | {
                "scale_height": H * fh}, key=jax.random.key(7 + i))
            rows.append(row(r, truth, f"H = {H:g} mm", name, time.perf_counter() - t0))
            print(rows[-1], flush=True)
        t0 = time.perf_counter()
        r = jaxvpt.fit(homogeneous, tgt, init={k: v * 2 for k, v in SIGMA.items()}, key=jax.random.key(70 + i))
        rows.append(row(r, truth, f"H = {H:g} mm", "homogeneous model, 2x dense", time.perf_counter() - t0))
        print(rows[-1], flush=True)
    command = "python experiments/fit_height_fog.py " + " ".join(sys.argv[1:] if argv is None else argv)
    (a.out / "fit_height_fog.json").write_text(json.dumps(dict(command=command, commit=commit, rows=rows), indent=1))
    lines = [
        "# Is height fog recovered, and what would a homogeneous fit have said?", "",
        f"{a.size}x{a.size} `height_fog` targets (sigma_t 1.5e-3, sigma_s 1.2e-3 per mm at the floor) at 4096 spp, "
        "max_depth 64, one per scale height H, fitted with default settings: as height fog (sigma_s, sigma_t, "
        "scale_height) from two starts, and as homogeneous fog (errors against the floor's coefficients).", "",
        f"Command: `{command.strip()}` (commit {commit}).", "",
        "| target | fit (start) | error (sigma_s, sigma_t, H) | error / reported error | correlation with H | "
        "misfit (sd) | warned | iterations | wall s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = ", ".join(f"{r['error'][q]:+.2%}" for q in r["error"])
        z = ", ".join(f"{r['z'][q]:+.1f}" for q in r["z"])
        c = ", ".join(f"{k} {v:+.2f}" for k, v in r["correlation"].items()) or "-"
        lines.append(f"| {r['case']} | {r['start']} | {e} | {z} | {c} | {r['misfit']:.3g} ({r['misfit_sd']:.2g}) | "
                     f"{'yes' if r['warned'] else 'no'} | {r['iterations']} ({r['result']}) | {r['wall_s']:.0f} |")
    fits = [r for r in rows if "homogeneous" not in r["start"]]
    ok3 = sum(all(abs(x) < 0.03 for x in r["error"].values()) for r in fits)
    okz = sum(all(abs(x) < 3 for x in r["z"].values()) for r in fits)
    lines += ["", f"Height-fog fits: {ok3} of {len(fits)} within 3% in every value, {okz} of {len(fits)} within 3 "
              "reported errors. The homogeneous fits quote the coefficients of a fog that does not exist "
              "(their errors are against the floor's), and warn."]
    (a.out / "fit_height_fog.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
