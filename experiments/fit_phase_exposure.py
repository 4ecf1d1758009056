"""Recovering g, and sigma under an unknown exposure, from 2.5x-off starts.

    python experiments/fit_phase_exposure.py              # 64x64 targets (~25 min on 2 cores)
    python experiments/fit_phase_exposure.py --report-only

Targets (64x64, ``--target-spp`` spp, depth 64, ``freeflight+equiangular``,
a key no fit uses, cached under ``--out/fit_targets/``):

* ``hg``: cornell_fog with Henyey-Greenstein g = 0.7; the fit recovers
  sigma_s, sigma_t and g from the scene file (isotropic) with sigma 2.5x too
  dense or too thin and g = 0.3;
* ``exposure``: cornell_fog's target times 0.6 (a photograph in other units);
  the fit recovers sigma_s, sigma_t and the exposure from exposure 1 and
  the same sigma starts.

Each case runs ``--keys`` fit keys with the default solver and settings.
Reports each value's error, error / reported error, the largest correlation,
the fit's warnings, iterations and wall time.  Outputs under ``--out``:
``fit_phase_exposure.json``, ``.md`` and ``.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import jaxvpt  # noqa: E402
from jaxvpt import io  # noqa: E402

sys.path.insert(0, str(HERE))
from provenance import head_commit, stored_commit  # noqa: E402

TRUE = {"sigma_s": 0.8e-3, "sigma_t": 1e-3, "g": 0.7, "exposure": 0.6}
STARTS = {"2.5x-dense": 2.5, "2.5x-thin": 0.4}
CASES = {"hg": ("sigma_s", "sigma_t", "g"), "exposure": ("sigma_s", "sigma_t", "exposure")}
CLOSE = {"sigma_s": 0.02, "sigma_t": 0.02, "exposure": 0.02, "g": 0.01}  # relative, g absolute


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--target-spp", type=int, default=4096)
    p.add_argument("--keys", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=128)
    p.add_argument("--spp", type=int, default=None, help="fit spp (default: jaxvpt.fit's)")
    p.add_argument("--max-depth", type=int, default=None, help="fit max_depth (default: jaxvpt.fit's)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--report-only", action="store_true")
    return p.parse_args(argv)


def scene(size, **kw):
    return jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml", width=size, height=size, **kw)


def target(case, args):
    """The case's target (rendered once, cached): ``hg`` with g = 0.7, ``exposure`` the
    isotropic one times 0.6."""
    kind = "cornell_fog" if case == "exposure" else f"cornell_fog_g{TRUE['g']}"
    path = args.out / "fit_targets" / f"{kind}_{args.size}x{args.size}_spp{args.target_spp}_d64.exr"
    if not path.exists():
        s = scene(args.size, spp=args.target_spp, max_depth=64, estimator="freeflight+equiangular")
        if case == "hg":
            s = eqx.tree_at(lambda s: s.medium.g, s, jnp.float32(TRUE["g"]), is_leaf=lambda x: x is None)
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_exr(path, np.asarray(jaxvpt.render_progressive(s, key=jax.random.key(2024), progress=False).mean))
    img = io.read_exr(path)
    return img * TRUE["exposure"] if case == "exposure" else img


def config(args):
    """The fit's settings: its defaults, with what the command line names."""
    changes = {k: v for k, v in (("spp", args.spp), ("max_depth", args.max_depth)) if v is not None}
    return jaxvpt.FitConfig(**changes)


def run(args) -> list:
    rows = []
    for case, params in CASES.items():
        tgt = target(case, args)
        for start, f in STARTS.items():
            init = {"sigma_s": f * TRUE["sigma_s"], "sigma_t": f * TRUE["sigma_t"]}
            init.update({"g": 0.3} if case == "hg" else {"exposure": 1.0})
            for k in range(args.keys):
                r = jaxvpt.fit(scene(args.size), tgt, params=params, init=init, key=jax.random.key(100 + k),
                               config=config(args), max_steps=args.max_steps)
                rows.append(row(case, start, k, r))
                print(case, start, k, {p: f"{rows[-1]['err'][p]:+.4f}" for p in params},
                      f"{r.iterations} it {r.wall_s:.1f} s", flush=True)
                io.write_json(args.out / "fit_phase_exposure.json", dict(rows=rows, commit=head_commit(),
                                                                         config=dict(size=args.size,
                                                                                     target_spp=args.target_spp)))
    return rows


def row(case, start, key, r) -> dict:
    err = {p: (r.values[p] - TRUE[p]) if p == "g" else r.values[p] / TRUE[p] - 1 for p in r.params}
    z = {p: (r.values[p] - TRUE[p]) / r.total_stderr[p] for p in r.params}
    c = np.abs(np.asarray(r.correlation) - np.eye(len(r.params)))
    return dict(case=case, start=start, key=key, params=list(r.params), values=r.values, total_stderr=r.total_stderr,
                err=err, z=z, max_correlation=float(c.max()), warnings=r.warnings, iterations=r.iterations,
                renders=r.renders, wall_s=r.wall_s, compile_s=r.timings["compile"], result=r.result)


def report(data, args) -> str:
    rows = data["rows"]
    md = ["# Are g, and sigma under an unknown exposure, recovered from 2.5x-off starts?", "",
          f"cornell_fog at {data['config']['size']}x{data['config']['size']}; targets at "
          f"{data['config']['target_spp']} spp, max_depth 64: Henyey-Greenstein g = {TRUE['g']} (`hg`), and the "
          f"isotropic target times {TRUE['exposure']} (`exposure`). Starts: sigma 2.5x too dense or too thin, g = 0.3, "
          "exposure 1. Default solver and settings.", "",
          f"Command: `python experiments/fit_phase_exposure.py`; commit "
          f"{stored_commit(data, Path(args.out) / 'fit_phase_exposure.json')}.", "",
          "| case | start | key | errors (g: absolute) | error / reported error | largest correlation | iterations | "
          "wall s | result |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        errs = ", ".join(f"{p} {r['err'][p]:+.3f}" if p == "g" else f"{p} {r['err'][p]:+.2%}" for p in r["params"])
        zs = ", ".join(f"{r['z'][p]:+.1f}" for p in r["params"])
        md.append(f"| {r['case']} | {r['start']} | {r['key']} | {errs} | {zs} | {r['max_correlation']:.3f} | "
                  f"{r['iterations']} | {r['wall_s']:.1f} | {r['result']} |")
    md += [""]
    for case in CASES:
        rs = [r for r in rows if r["case"] == case]
        close = sum(all(abs(r["err"][p]) <= CLOSE[p] for p in r["params"]) for r in rs)
        within = sum(all(abs(r["z"][p]) <= 3 for p in r["params"]) for r in rs)
        warned = sum(any("strongly correlated" in w for w in r["warnings"]) for r in rs)
        mean = ", ".join(f"{p} {np.mean([r['err'][p] for r in rs]):+.3f}" if p == "g" else
                         f"{p} {np.mean([r['err'][p] for r in rs]):+.2%}" for p in CASES[case])
        md.append(f"- `{case}`: {close} of {len(rs)} fits within 2% (g within 0.01) in every value, {within} within 3 "
                  f"reported errors; {warned} warned of a strong correlation; mean error {mean}.")
    md += ["", "The fits of a case share one target, so that target's noise moves them together: their mean error "
           "is one draw of it, not a bias measured over targets."]
    return "\n".join(md) + "\n"


def plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = data["rows"]
    fig, axes = plt.subplots(1, len(CASES), figsize=(11, 4))
    for ax, case in zip(axes, CASES):
        rs = [r for r in rows if r["case"] == case]
        for j, p in enumerate(CASES[case]):
            xs = [i + 0.25 * (j - 1) for i in range(len(rs))]
            ax.errorbar(xs, [r["z"][p] for r in rs], yerr=1.0, fmt="o", capsize=3, label=p)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(range(len(rs)), [f"{r['start']}\nkey {r['key']}" for r in rs], fontsize=8)
        ax.set_ylabel("(fit - truth) / reported error")
        ax.set_title(f"{case}: {', '.join(CASES[case])}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    args = parse_args(argv)
    if not args.report_only:
        run(args)
    data = json.loads((args.out / "fit_phase_exposure.json").read_text())
    (args.out / "fit_phase_exposure.md").write_text(report(data, args))
    plot(data, args.out / "fit_phase_exposure.png")
    print(report(data, args))


if __name__ == "__main__":
    main()
