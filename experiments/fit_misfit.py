"""Does the fit say when its model cannot explain the target?  Homogeneous fits of height fog.

    python experiments/fit_misfit.py                 # 64x64 targets, ~10 min on 2 cores
    python experiments/fit_misfit.py --size 32 --keys 2

Targets (``--size``, 4096 spp, max_depth 64, free flight, their own keys): ``cornell_fog``
(homogeneous: the model matches) and ``height_fog`` at scale heights ``--heights`` (sigma_t
1.5e-3 and sigma_s 1.2e-3 at the floor).  Each is fitted with ``cornell_fog`` (homogeneous,
``sigma_s`` and ``sigma_t``) from ``sigma_s = 1.5e-3, sigma_t = 3e-3``, default settings,
``--keys`` fit keys each.  Reports the fitted values (what a user would have quoted), the
misfit and its standard deviation for a matching model (:mod:`jaxvpt.fitting.goodness`) and
whether the fit warned.  Writes ``--out/fit_misfit.{json,md}``.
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

START = {"sigma_s": 1.5e-3, "sigma_t": 3e-3}


def target(name: str, size: int, scale_height=None, key: int = 0) -> np.ndarray:
    scene = jaxvpt.load_scene(name, width=size, height=size, max_depth=64)
    if scale_height is not None:
        scene = eqx.tree_at(lambda s: s.medium.scale_height, scene, jnp.float32(scale_height))
    return np.asarray(jaxvpt.render(scene, key=jax.random.key(key), spp=4096, estimator="freeflight"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--heights", default="250,1000", help="scale heights of the height-fog targets (mm)")
    p.add_argument("--keys", type=int, default=1, help="fit keys per target")
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    commit = head_commit()  # (the code that runs, whatever is committed while it runs)
    model = jaxvpt.load_scene("cornell_fog")
    cases = [("cornell_fog (homogeneous)", target("cornell_fog", a.size, key=11))]
    cases += [(f"height_fog, scale height {h:g} mm", target("height_fog", a.size, float(h), key=12 + i))
              for i, h in enumerate(float(x) for x in a.heights.split(","))]
    rows = []
    for name, tgt in cases:
        for k in range(a.keys):
            t0 = time.perf_counter()
            r = jaxvpt.fit(model, tgt, init=START, key=jax.random.key(100 + k))
            rows.append(dict(case=name, key=k, values=r.values, error=r.total_stderr, misfit=r.misfit,
                             misfit_sd=r.misfit_sd, warned=any("does not explain" in w for w in r.warnings),
                             iterations=r.iterations, wall_s=time.perf_counter() - t0))
            print(f"{name} key {k}: sigma_s {r.values['sigma_s']:.4g} sigma_t {r.values['sigma_t']:.4g} "
                  f"misfit {r.misfit:.3g} (1 +- {r.misfit_sd:.2g}) warned {rows[-1]['warned']}", flush=True)
    command = "python experiments/fit_misfit.py " + " ".join(sys.argv[1:] if argv is None else argv)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fit_misfit.json").write_text(json.dumps(dict(command=command, commit=commit, rows=rows), indent=1))
    lines = [
        "# Does the fit say when its model cannot explain the target?",
        "",
        f"{a.size}x{a.size} targets at 4096 spp, max_depth 64, each fitted with the homogeneous `cornell_fog` "
        "model (sigma_s, sigma_t) from sigma_s = 1.5e-3, sigma_t = 3e-3, default settings. Height fog: sigma_t "
        "1.5e-3 and sigma_s 1.2e-3 per mm at the floor. The misfit is about 1 (within its standard deviation) "
        "where the model explains the target; the fit warns above 1 + 5 sd.",
        "",
        f"Command: `{command.strip()}` (commit {commit}).",
        "",
        "| target | key | fitted sigma_s | fitted sigma_t | misfit | its sd (matching model) | warned | iterations |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        v, e = r["values"], r["error"]
        lines.append(f"| {r['case']} | {r['key']} | {v['sigma_s']:.4g} +- {e['sigma_s'] / v['sigma_s']:.1%} | "
                     f"{v['sigma_t']:.4g} +- {e['sigma_t'] / v['sigma_t']:.1%} | {r['misfit']:.3g} | "
                     f"{r['misfit_sd']:.2g} | {'yes' if r['warned'] else 'no'} | {r['iterations']} |")
    (a.out / "fit_misfit.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
