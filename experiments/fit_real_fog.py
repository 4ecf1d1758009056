"""Recovering real fog (forward scattering, coloured, under an unknown exposure) from 2.5x-off starts.

    python experiments/fit_real_fog.py                    # 64x64 targets (~45 min on 2 cores)
    python experiments/fit_real_fog.py --cases rgb --targets 1
    python experiments/fit_real_fog.py --report-only

Targets (``--size``, ``--target-spp`` spp, depth 64, ``freeflight+equiangular``,
``--targets`` independent keys no fit uses, cached under ``--out/fit_targets/``):

* ``hg``: ``droplet_fog`` (g = 0.7); the fit recovers sigma_s, sigma_t and g
  from ``cornell_fog`` (isotropic), g starting at 0.3 (sigma dense) or 0.9
  (sigma thin);
* ``exposure``: ``cornell_fog`` times 0.6 (a photograph in other units); the
  fit recovers sigma_s, sigma_t and the exposure from exposure 1;
* ``rgb``: ``haze_rgb`` (coloured); the fit recovers sigma_s and sigma_t per
  channel (6 values) from a grey start.

Starts: sigma 2.5x too dense or too thin (for ``rgb`` 2.5x or 0.4x the
channels' mean, so 1.9-3.7x off per channel).  Each (target, start) runs
``--keys`` fit keys with the default solver and settings; every fit has a key
of its own (fits that shared one would share their Monte Carlo noise, so their
errors would lean together).  Reports each
value's error, error / reported error, the largest correlation, the fit's
warnings, iterations and wall time.  Outputs under ``--out``:
``fit_real_fog.json``, ``.md`` and ``.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import jaxvpt  # noqa: E402
from jaxvpt import io  # noqa: E402

sys.path.insert(0, str(HERE))
from provenance import head_commit, stored_commit  # noqa: E402

EXPOSURE = 0.6
# case: (target scene, fit scene, fitted values, truth)
CASES = {
    "hg": ("droplet_fog", "cornell_fog", ("sigma_s", "sigma_t", "g"), {"sigma_s": 0.8e-3, "sigma_t": 1e-3, "g": 0.7}),
    "exposure": (
        "cornell_fog",
        "cornell_fog",
        ("sigma_s", "sigma_t", "exposure"),
        {"sigma_s": 0.8e-3, "sigma_t": 1e-3, "exposure": EXPOSURE},
    ),
    "rgb": (
        "haze_rgb",
        "haze_rgb",
        ("sigma_s", "sigma_t"),
        {"sigma_s": [0.7e-3, 1.1e-3, 1.6e-3], "sigma_t": [0.9e-3, 1.3e-3, 1.8e-3]},
    ),
}
# the starts: sigma times the (channel-mean) truth, with g or the exposure where fitted
STARTS = {
    "hg": {"2.5x-dense, g 0.3": (2.5, {"g": 0.3}), "2.5x-thin, g 0.9": (0.4, {"g": 0.9})},
    "exposure": {"2.5x-dense": (2.5, {"exposure": 1.0}), "2.5x-thin": (0.4, {"exposure": 1.0})},
    "rgb": {"2.5x-dense": (2.5, {}), "2.5x-thin": (0.4, {})},
}
CLOSE = {"sigma_s": 0.02, "sigma_t": 0.02, "exposure": 0.02, "g": 0.01}  # relative, g absolute


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated: " + ", ".join(CASES))
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--target-spp", type=int, default=4096)
    p.add_argument("--targets", type=int, default=3, help="independent targets per case")
    p.add_argument("--keys", type=int, default=1, help="fit keys per target and start")
    p.add_argument("--max-steps", type=int, default=None, help="iterations at most (default: jaxvpt.fit's)")
    p.add_argument("--spp", type=int, default=None, help="fit spp (default: jaxvpt.fit's)")
    p.add_argument("--max-depth", type=int, default=None, help="fit max_depth (default: jaxvpt.fit's)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    args.cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        p.error(f"unknown case(s) {', '.join(unknown)}: choose from {', '.join(CASES)}")
    return args


def scene(name, size, **kw):
    return jaxvpt.load_scene(ROOT / "scenes" / f"{name}.toml", width=size, height=size, **kw)


def target(case, t, args):
    """Target ``t`` of the case (rendered once with key 2024 + t, cached)."""
    name = CASES[case][0]
    path = args.out / "fit_targets" / f"{name}_{args.size}x{args.size}_spp{args.target_spp}_d64_t{t}.exr"
    if not path.exists():
        s = scene(name, args.size, spp=args.target_spp, max_depth=64, estimator="freeflight+equiangular")
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_exr(path, np.asarray(jaxvpt.render_progressive(s, key=jax.random.key(2024 + t), progress=False).mean))
    img = io.read_exr(path)
    return img * EXPOSURE if case == "exposure" else img


def config(args):
    """The fit's settings: its defaults, with what the command line names."""
    changes = {k: v for k, v in (("spp", args.spp), ("max_depth", args.max_depth)) if v is not None}
    return jaxvpt.FitConfig(**changes)


def starts(case):
    """(label, init) for each start of the case."""
    truth = CASES[case][3]
    for label, (f, others) in STARTS[case].items():
        yield label, {p: f * float(np.mean(truth[p])) for p in ("sigma_s", "sigma_t")} | others


def run(args, command: str) -> list:
    path = args.out / "fit_real_fog.json"
    stored = json.loads(path.read_text()) if path.exists() else {}
    rows = stored.get("rows", [])
    commands = stored.get("commands", []) + [command]  # (the runs whose rows the file keeps, in order)
    rows = [r for r in rows if r["case"] not in args.cases]  # this run's cases are measured afresh
    for case in args.cases:
        _, fit_scene, params, truth = CASES[case]
        for t in range(args.targets):
            tgt = target(case, t, args)
            for si, (label, init) in enumerate(starts(case)):
                for k in range(args.keys):
                    fit_key = 100 + k + 1000 * t + 500 * si  # (distinct for every target, start and key)
                    r = jaxvpt.fit(
                        scene(fit_scene, args.size),
                        tgt,
                        params=params,
                        init=init,
                        key=jax.random.key(fit_key),
                        config=config(args),
                        max_steps=args.max_steps,
                    )
                    rows.append(row(case, t, label, fit_key, r, truth))
                    print(case, t, label, fit_key, format_errors(rows[-1]), f"{r.iterations} it {r.wall_s:.1f} s",
                          flush=True)
                    io.write_json(
                        path,
                        dict(rows=rows, commit=head_commit(), commands=commands,
                             config=dict(size=args.size, target_spp=args.target_spp)),
                    )
    return rows


def row(case, t, start, key, r, truth) -> dict:
    def err(p, v):
        return np.asarray(v) - truth[p] if p == "g" else np.asarray(v) / np.asarray(truth[p]) - 1

    err_ = {p: np.ravel(err(p, r.values[p])).tolist() for p in r.params}
    z = {
        p: np.ravel((np.asarray(r.values[p]) - np.asarray(truth[p])) / np.asarray(r.total_stderr[p])).tolist()
        for p in r.params
    }
    c = np.abs(np.asarray(r.correlation) - np.eye(len(r.correlation)))
    i, j = np.unravel_index(np.argmax(c), c.shape)
    labels = r.labels or list(r.params)
    return dict(
        case=case,
        target=t,
        start=start,
        key=key,
        params=list(r.params),
        values=r.values,
        total_stderr=r.total_stderr,
        err=err_,
        z=z,
        max_correlation=float(c.max()),
        max_pair=[labels[i], labels[j]],
        warnings=r.warnings,
        iterations=r.iterations,
        renders=r.renders,
        wall_s=r.wall_s,
        compile_s=r.timings["compile"],
        result=r.result,
    )


def format_errors(r) -> str:
    def one(p, e):
        return f"{e:+.3f}" if p == "g" else f"{e:+.2%}"

    return ", ".join(f"{p} " + "/".join(one(p, e) for e in r["err"][p]) for p in r["params"])


def close(r) -> bool:
    return all(abs(e) <= CLOSE[p] for p in r["params"] for e in r["err"][p])


def within(r, n=3) -> bool:
    return all(abs(z) <= n for p in r["params"] for z in r["z"][p])


def mean_error(rs) -> str:
    """The mean error over the targets (each target's fits averaged first: its noise is common to them)
    with its standard error."""
    targets = sorted({r["target"] for r in rs})
    out = []
    for p in rs[0]["params"]:
        per = np.array([np.mean([r["err"][p] for r in rs if r["target"] == t], axis=0) for t in targets])
        m = per.mean(0)
        se = per.std(0, ddof=1) / np.sqrt(len(targets)) if len(targets) > 1 else None  # (one target: no spread)
        fmt = "{:+.3f}" if p == "g" else "{:+.2%}"
        bars = [None] * np.size(m) if se is None else np.ravel(se)
        out.append(f"{p} " + "/".join(fmt.format(a) + ("" if b is None else " +- " + fmt.format(b).lstrip("+"))
                                      for a, b in zip(np.ravel(m), bars)))
    return ", ".join(out) + f" over {len(targets)} targets"


def report(data, args) -> str:
    rows = data["rows"]
    size, spp = data["config"]["size"], data["config"]["target_spp"]
    md = [
        "# Is real fog recovered: g, coloured sigma, sigma under an unknown exposure?",
        "",
        f"{size}x{size} targets at {spp} spp, max_depth 64, each case on independent targets: `droplet_fog` "
        f"(Henyey-Greenstein g = 0.7) fitted from the isotropic scene (`hg`), `cornell_fog` times {EXPOSURE} "
        "(`exposure`), `haze_rgb` fitted per channel (`rgb`, 6 values). Starts: sigma 2.5x too dense or too thin "
        "(`rgb`: of the channels' mean; 1.9-3.7x off per channel), the dense one with g = 0.3 "
        "and the thin one with g = 0.9, "
        "exposure 1. Default solver and settings.",
        "",
        "Command: " + "; then ".join(f"`{c}`" for c in data.get("commands", ["python experiments/fit_real_fog.py"]))
        + "; commit "
        f"{stored_commit(data, Path(args.out) / 'fit_real_fog.json')}.",
        "",
        "| case | target | start | key | errors (g: absolute; rgb: r/g/b) | error / reported error | "
        "largest correlation | iterations | wall s | result |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        zs = ", ".join("/".join(f"{z:+.1f}" for z in r["z"][p]) for p in r["params"])
        md.append(
            f"| {r['case']} | {r['target']} | {r['start']} | {r['key']} | {format_errors(r)} | {zs} | "
            f"{r['max_correlation']:.3f} ({' / '.join(r['max_pair'])}) | {r['iterations']} | "
            f"{r['wall_s']:.1f} | {r['result']} |"
        )
    md += [""]
    for case in CASES:
        rs = [r for r in rows if r["case"] == case]
        if not rs:
            continue
        warned = sum(any("strongly correlated" in w for w in r["warnings"]) for r in rs)
        reached = sum(r["result"] == "successful" for r in rs)
        md.append(
            f"- `{case}`: {sum(map(close, rs))} of {len(rs)} fits within 2% (g within 0.01) in every value, "
            f"{sum(map(within, rs))} within 3 reported errors, {reached} reached the tolerance; {warned} warned of "
            f"a strong correlation; mean error {mean_error(rs)}."
        )
    return "\n".join(md) + "\n"


def plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [c for c in CASES if any(r["case"] == c for r in data["rows"])]
    fig, axes = plt.subplots(1, len(cases), figsize=(5.5 * len(cases), 4.5), squeeze=False)
    for ax, case in zip(axes[0], cases):
        rs = [r for r in data["rows"] if r["case"] == case]
        names = [
            f"{p}[{c}]" if len(r["z"][p]) > 1 else p
            for r in rs[:1]
            for p in r["params"]
            for c in ("rgb"[: len(r["z"][p])])
        ]
        zs = np.array([[z for p in r["params"] for z in r["z"][p]] for r in rs])
        for j, name in enumerate(names):
            xs = np.arange(len(rs)) + 0.7 * (j / max(len(names) - 1, 1) - 0.5)
            ax.errorbar(xs, zs[:, j], yerr=1.0, fmt="o", ms=3, capsize=2, label=name)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(range(len(rs)), [f"t{r['target']} {r['start']}" for r in rs], fontsize=7, rotation=30, ha="right")
        ax.set_ylabel("(fit - truth) / reported error")
        ax.set_title(f"{case}: {', '.join(CASES[case][2])}")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    args = parse_args(argv)
    if not args.report_only:
        run(args, ("python experiments/fit_real_fog.py " + " ".join(sys.argv[1:] if argv is None else argv)).strip())
    data = json.loads((args.out / "fit_real_fog.json").read_text())
    (args.out / "fit_real_fog.md").write_text(report(data, args))
    plot(data, args.out / "fit_real_fog.png")
    print(report(data, args))


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
