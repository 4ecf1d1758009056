"""What height fog costs against homogeneous fog: render speed and a cold fit, same run.

    python experiments/height_fog_cost.py            # ~5 min on 2 cores
    python experiments/height_fog_cost.py --repeats 1

Renders: ``bench.py --one`` (a fresh process each) of ``cornell_fog`` and ``height_fog``
with ``freeflight`` and ``freeflight+equiangular`` at 64x64, 64 spp, max_depth 8,
interleaved ``--repeats`` times.  Fits: ``jaxvpt fit`` from process start with an empty
cache, interleaved: the homogeneous 64x64 target of ``fit_targets/`` fitted with
``cornell_fog`` (sigma_s, sigma_t) from ``sigma_s = 1.5e-3, sigma_t = 3e-3``, and a 64x64
height-fog target (4096 spp, depth 64, key 1, cached in ``fit_targets/``) fitted with
``height_fog`` (sigma_s, sigma_t, scale_height) from ``2.4e-3, 3e-3, 500``.  Writes
``--out/height_fog_cost.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

TARGETS = HERE / "results" / "fit_targets"
HOMOGENEOUS = TARGETS / "cornell_fog_64x64_spp4096_d64.exr"
HEIGHT = TARGETS / "height_fog_64x64_spp4096_d64.exr"
FITS = {
    "homogeneous": [str(HOMOGENEOUS), "--scene", "cornell_fog", "--init", "sigma_s=1.5e-3,sigma_t=3e-3"],
    "height fog": [str(HEIGHT), "--scene", "height_fog", "--params", "sigma_s,sigma_t,scale_height",
                   "--init", "sigma_s=2.4e-3,sigma_t=3e-3,scale_height=500"],
}


def height_target() -> None:
    if HEIGHT.exists():
        return
    import jax

    import jaxvpt
    from jaxvpt.io import files

    scene = jaxvpt.load_scene("height_fog", width=64, height=64, max_depth=64)
    files.write_exr(HEIGHT, np.asarray(jaxvpt.render(scene, key=jax.random.key(1), spp=4096, estimator="freeflight")))


def render_speed(scene: str, estimator: str) -> float:
    cmd = [sys.executable, str(HERE / "bench.py"), "--one", scene, estimator, "--size", "64", "--spp", "64",
           "--max-depth", "8", "--repeats", "3"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["mpaths_s"]


def cold_fit(args: list) -> dict:
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(["jaxvpt", "fit", *args, "--json", f"{tmp}/fit.json"], check=True, capture_output=True,
                       env=os.environ | {"JAXVPT_CACHE_DIR": cache})
        wall = time.perf_counter() - t0
        r = json.loads(Path(f"{tmp}/fit.json").read_text())
    return dict(wall_s=wall, values=r["values"], error=r["total_stderr"], iterations=r["iterations"],
                misfit=r["misfit"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    commit = head_commit()
    height_target()
    speed = {(s, e): [] for s in ("cornell_fog", "height_fog") for e in ("freeflight", "freeflight+equiangular")}
    fits = {k: [] for k in FITS}
    for _ in range(a.repeats):
        for s, e in speed:
            speed[(s, e)].append(render_speed(s, e))
        for k, args in FITS.items():
            fits[k].append(cold_fit(args))
            print(k, fits[k][-1], flush=True)
    command = "python experiments/height_fog_cost.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = ["# What height fog costs against homogeneous fog", "",
             f"Command: `{command.strip()}` (commit {commit}); {os.cpu_count()} cores, interleaved, "
             f"{a.repeats} repeats.", "",
             "| estimator | homogeneous M paths/s | height fog M paths/s | ratio (per repeat) |", "|---|---|---|---|"]
    for e in ("freeflight", "freeflight+equiangular"):
        h, f = speed[("cornell_fog", e)], speed[("height_fog", e)]
        lines.append(f"| {e} | {' / '.join(f'{x:.3f}' for x in h)} | {' / '.join(f'{x:.3f}' for x in f)} | "
                     f"{' / '.join(f'{y / x:.2f}x' for x, y in zip(h, f))} |")
    lines += ["", "| cold `jaxvpt fit` (64x64) | wall s (per repeat) | iterations | misfit | values |",
              "|---|---|---|---|---|"]
    for k, rs in fits.items():
        v = rs[-1]["values"]
        walls = " / ".join(f"{r['wall_s']:.1f}" for r in rs)
        lines.append(f"| {k} | {walls} | "
                     f"{' / '.join(str(r['iterations']) for r in rs)} | {rs[-1]['misfit']:.3f} | "
                     + ", ".join(f"{q} {x:.5g}" for q, x in v.items()) + " |")
    ratio = [h["wall_s"] / c["wall_s"] for c, h in zip(fits["homogeneous"], fits["height fog"])]
    lines += ["", f"Height fog's cold fit takes {' / '.join(f'{x:.2f}x' for x in ratio)} the homogeneous one's "
              "(it fits one value more and renders its medium lengths in closed form)."]
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "height_fog_cost.md").write_text("\n".join(lines) + "\n")
    (a.out / "height_fog_cost.json").write_text(json.dumps(dict(
        command=command, commit=commit, speed={f"{s}/{e}": v for (s, e), v in speed.items()}, fits=fits), indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
