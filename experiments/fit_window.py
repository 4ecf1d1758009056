"""How far does the scatter of the averaged rows say the estimate is from the truth?

    python experiments/fit_window.py --kind hg --keys 2,3

Fits one key of ``fit_bias.py``'s ``truth`` protocol (the same target and fit
keys) and, over the final averaging window, compares three Monte Carlo errors
of the estimate (the mean of the points the whole steps land on):

* ``reported``: the fit's own, from the landing points' spread and their lag-1
  autocorrelation;
* ``from the iterates``: the same mean written as the iterates' mean plus
  ``(y_end - y_start) / (a K)`` (``a``: the step's gain, ``K`` rows), its error
  from the iterates' spread and their lag-1 autocorrelation;
* the error itself, against the truth (one draw: compare over keys).

Rows are rebuilt from the iterates as ``y + (y_next - y) / a`` (every change
of the gain restarts the window, so the gain is constant over it).  Writes
``--out/fit_window_KIND.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from fit_bias import KINDS, errors, truth_of  # noqa: E402
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.fitting import FitConfig, image_solver  # noqa: E402


def ar1_stderr(x):
    """Standard error of the mean of ``x`` with its lag-1 autocorrelation (not clipped)."""
    d = x - x.mean()
    rho = float(d[1:] @ d[:-1] / (d @ d))
    return float(x.std(ddof=1) / np.sqrt(len(x)) * np.sqrt((1 + rho) / (1 - rho))), rho


def window_stats(r, log, params, truth, gain):
    """Per value: reported, from-the-iterates and actual error of the final window's estimate."""
    lo = len(log) - log[-1]["averaged"]
    out = {}
    for q in params:
        y = np.array([float(np.ravel(c["values"][q])[0]) for c in log[lo - 1:]])  # (one channel: grey, hg)
        land = y[:-1] + (y[1:] - y[:-1]) / gain
        se_iter, rho_iter = ar1_stderr(y[1:])
        end = np.sqrt(2.0) * y[1:].std(ddof=1) / (gain * len(land))
        scale = 1.0 if q == "g" else float(np.ravel(truth[q])[0])
        out[q] = dict(
            rows=len(land), reported=float(np.ravel(r.mc_stderr[q])[0]) / scale,
            from_iterates=float(np.hypot(se_iter, end)) / scale, rho_iterates=rho_iter, expected_rho=1.0 - gain,
            landing_sd=float(land.std(ddof=1)) / scale, landing_mean_check=float(land.mean()) / scale,
            error=float(errors(q, r.values[q], truth[q])[0]),
        )
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", choices=("grey", "hg"), default="hg")
    p.add_argument("--keys", default="2,3", help="comma-separated key indices (as fit_bias.py's)")
    p.add_argument("--truth-steps", type=int, default=128)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    scene_name, params = KINDS[a.kind]
    scene = jaxvpt.load_scene(scene_name, width=32, height=32, max_depth=24)
    truth = truth_of(a.kind, scene)
    rows = []
    for k in (int(x) for x in a.keys.split(",")):
        target = np.asarray(jaxvpt.render(scene, key=jax.random.key(2024 + k), spp=16384, estimator="freeflight"))
        log = []
        r = jaxvpt.fit(scene, target, params=params, init={q: float(np.ravel(v)[0]) for q, v in truth.items()},
                       solver=image_solver(params, tol=0.0), config=FitConfig(max_depth=24), max_steps=a.truth_steps,
                       key=jax.random.key(100 + k), callback=log.append)
        row = dict(key=k, gain=r.gain, pairs=r.pairs, values=window_stats(r, log, params, truth, r.gain))
        rows.append(row)
        for q, v in row["values"].items():
            print(f"key {k} {q}: reported {v['reported']:.4g}, from the iterates {v['from_iterates']:.4g}, "
                  f"error {v['error']:+.4g}; iterates' lag-1 {v['rho_iterates']:.2f} (1 - gain: "
                  f"{v['expected_rho']:.2f})", flush=True)
    doc = dict(kind=a.kind, rows=rows, command="python experiments/fit_window.py " + " ".join(sys.argv[1:]),
               commit=head_commit())
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"fit_window_{a.kind}.json").write_text(json.dumps(doc, indent=2) + "\n")
    (a.out / f"fit_window_{a.kind}.md").write_text(markdown(doc))


def markdown(doc) -> str:
    lines = [f"# Does the averaged rows' scatter give the estimate's Monte Carlo error? ({doc['kind']})", "",
             "`fit_bias.py`'s `truth` protocol per key (32x32, max_depth 24, 16384-spp target, 128 iterations "
             "from the truth). Errors relative (g: absolute). `from the iterates`: the landing points' mean "
             "written as the iterates' mean plus `(y_end - y_start) / (a K)`.", "",
             f"Command: `{doc['command']}` (commit {doc['commit']}).", "",
             "| key | value | rows | gain | reported | from the iterates | error | iterates' lag-1 | 1 - gain |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        for q, v in r["values"].items():
            lines.append(f"| {r['key']} | {q} | {v['rows']} | {r['gain']:.3f} | {v['reported']:.4f} | "
                         f"{v['from_iterates']:.4f} | {v['error']:+.4f} | {v['rho_iterates']:.2f} | "
                         f"{v['expected_rho']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
