"""Recovering sigma_s and sigma_t: a recovery study and a settings sweep.

    python experiments/fit_fog.py                       # recovery study (32x32; ~20 min on 2 cores)
    python experiments/fit_fog.py --part sweep          # error vs wall time for spp, image size, max_depth
    python experiments/fit_fog.py --size 16 --truths cornell_fog --solvers lm   # quick look

Targets are rendered at ``--target-spp`` and ``--target-depth`` (deep: no
truncation bias) with ``freeflight+equiangular`` and a key no fit uses, and
cached as EXR under ``--out/fit_targets/``.

* ``--part recovery``: for each truth (the scenes thin, cornell_fog, dense,
  white) and each start (both coefficients 5x too large, both 5x too small),
  fit with every solver (``gn``, the default; ``lm``, ``bfgs`` and the
  first-order baseline ``adam``).  Reports the final relative error of each coefficient,
  the first iteration at which both are within 1% (and whether they stay
  there), iterations, renders and wall time (compile time separately: a
  warm-up fit compiles first).
* ``--part sweep``: the default truth from the 5x-too-dense start with the
  first of ``--solvers``, over spp x image size x max_depth, ``--sweep-keys``
  fit keys each: the RMS relative error of each coefficient against wall
  time.

Outputs under ``--out``: ``fit_fog_{part}.json``, ``.md`` and ``.png``.
"""

from __future__ import annotations

import argparse
import itertools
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
from jaxvpt.fitting import FitConfig, image_solver  # noqa: E402
from jaxvpt.fitting.driver import SOLVERS  # noqa: E402

sys.path.insert(0, str(HERE))
from provenance import head_commit, stored_commit  # noqa: E402

TRUTHS = ("thin", "cornell_fog", "dense", "white")
STARTS = {"5x-dense": 5.0, "5x-thin": 0.2}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--part", choices=("recovery", "sweep"), default="recovery")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--spp", type=int, default=None, help="fit spp (default: jaxvpt.fit's)")
    p.add_argument("--max-depth", type=int, default=None, help="fit max_depth (default: jaxvpt.fit's)")
    p.add_argument("--estimator", default=None, help="fit estimator (default: jaxvpt.fit's)")
    p.add_argument("--truths", default=",".join(TRUTHS))
    p.add_argument("--starts", default=",".join(STARTS))
    p.add_argument("--solvers", default=",".join(SOLVERS))
    p.add_argument("--max-steps", type=int, default=128)
    p.add_argument("--tol", type=float, default=0.005, help="gn's stopping tolerance (see jaxvpt.fit)")
    p.add_argument("--target-spp", type=int, default=1024)
    p.add_argument("--target-depth", type=int, default=64)
    p.add_argument("--sweep-spp", default="4,16,64")
    p.add_argument("--sweep-sizes", default="16,32,64")
    p.add_argument("--sweep-depths", default="4,8,24")
    p.add_argument("--sweep-keys", type=int, default=3)
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--report-only", action="store_true", help="rewrite the markdown and plot from --out's JSON")
    a = p.parse_args(argv)
    a.truths, a.starts, a.solvers = a.truths.split(","), a.starts.split(","), a.solvers.split(",")
    for s in a.starts:
        if s not in STARTS:
            p.error(f"unknown start {s!r}; expected some of {list(STARTS)}")
    return a


def load(name, size, **kw):
    return jaxvpt.load_scene(ROOT / "scenes" / f"{name}.toml", width=size, height=size, **kw)


def target(name, size, args):
    path = args.out / "fit_targets" / f"{name}_{size}x{size}_spp{args.target_spp}_d{args.target_depth}.exr"
    if not path.exists():
        s = load(name, size, spp=args.target_spp, max_depth=args.target_depth, estimator="freeflight+equiangular")
        r = jaxvpt.render_progressive(s, key=jax.random.key(2024), progress=False)
        io.write_exr(path, np.asarray(r.mean))
    return io.read_exr(path)


def truth_of(name):
    s = load(name, 4)
    return float(s.medium.sigma_s), float(s.medium.sigma_t)


def config(args, spp=None, max_depth=None):
    """The fit's settings: its defaults, with what the command line names."""
    over = dict(spp=spp or args.spp, max_depth=max_depth or args.max_depth, estimator=args.estimator)
    return FitConfig(**{k: v for k, v in over.items() if v is not None})


def solver_of(name, args):
    return image_solver(tol=args.tol) if name == "gn" else name


def one_fit(scene, tgt, init, solver, args, key, spp=None, max_depth=None):
    r = jaxvpt.fit(
        scene,
        tgt,
        init=init,
        solver=solver_of(solver, args),
        config=config(args, spp, max_depth),
        key=key,
        max_steps=args.max_steps,
    )
    setup_s = r.timings["trace"] + r.timings["lower"] + r.timings["compile"] + r.timings["cache_load"]
    return r, [t - setup_s for t in r.time_history]


def within_1pct(r, truth, times):
    """(first iteration both estimates are within 1%, seconds to it, they stay within 1% afterwards).

    The estimate is what the fit would return if stopped there (gn: the running average)."""
    ok = [
        abs(v["sigma_s"] / truth[0] - 1) < 0.01 and abs(v["sigma_t"] / truth[1] - 1) < 0.01 for v in r.estimate_history
    ]
    if True not in ok:
        return None, None, False
    i = ok.index(True)
    return i + 1, times[i] if i < len(times) else None, all(ok[i:])


def warm_up(scene, tgt, solver, args, spp=None, max_depth=None):
    """A short fit that compiles the solver's program for these settings."""
    jaxvpt.fit(
        scene,
        tgt,
        solver=solver_of(solver, args),
        config=config(args, spp, max_depth),
        key=jax.random.key(99),
        max_steps=2,
    )


def recovery(args):
    rows = []
    for name in args.truths:
        truth = truth_of(name)
        tgt = target(name, args.size, args)
        scene = load(name, args.size)
        for solver in args.solvers:  # warm-up: compile this solver's program once
            warm_up(scene, tgt, solver, args)
        for start, solver in itertools.product(args.starts, args.solvers):
            f = STARTS[start]
            init = dict(sigma_s=truth[0] * f, sigma_t=truth[1] * f)
            r, times = one_fit(scene, tgt, init, solver, args, jax.random.key(7))
            it1, t1, settled = within_1pct(r, truth, times)
            row = dict(
                truth=name,
                start=start,
                solver=solver,
                sigma_s=r.values["sigma_s"],
                sigma_t=r.values["sigma_t"],
                err_s=r.values["sigma_s"] / truth[0] - 1,
                err_t=r.values["sigma_t"] / truth[1] - 1,
                error_s=r.total_stderr["sigma_s"],
                error_t=r.total_stderr["sigma_t"],
                z_s=(r.values["sigma_s"] - truth[0]) / r.total_stderr["sigma_s"],
                z_t=(r.values["sigma_t"] - truth[1]) / r.total_stderr["sigma_t"],
                iterations=r.iterations,
                renders=r.renders,
                pairs=r.pairs,
                wall_s=r.timings["solve"],
                compile_s=r.timings["compile"],
                result=r.result,
                estimator=r.estimator,
                first_1pct_iteration=it1,
                first_1pct_s=t1,
                settled_1pct=settled,
                warnings=r.warnings,
            )
            rows.append(row)
            print(
                f"{name:12s} {start:9s} {solver:5s} sigma_s {row['err_s']:+7.1%} sigma_t {row['err_t']:+7.1%} "
                f"(z {row['z_s']:+.1f} {row['z_t']:+.1f}) {r.iterations:3d} it {row['wall_s']:6.1f} s  1%: {it1}",
                flush=True,
            )
            io.write_json(
                args.out / "fit_fog_recovery.json", dict(config=vars_of(args), rows=rows, commit=head_commit())
            )
    return rows


def vars_of(args):
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}


def sweep(args):
    rows = []
    name = "cornell_fog"
    truth = truth_of(name)
    spps = [int(x) for x in args.sweep_spp.split(",")]
    sizes = [int(x) for x in args.sweep_sizes.split(",")]
    depths = [int(x) for x in args.sweep_depths.split(",")]
    for size in sizes:
        tgt = target(name, size, args)
        scene = load(name, size)
        for spp, depth in itertools.product(spps, depths):
            warm_up(scene, tgt, args.solvers[0], args, spp, depth)
            es, et, ws = [], [], []
            for k in range(args.sweep_keys):
                r, _ = one_fit(
                    scene,
                    tgt,
                    dict(sigma_s=5 * truth[0], sigma_t=5 * truth[1]),
                    args.solvers[0],
                    args,
                    jax.random.key(100 + k),
                    spp=spp,
                    max_depth=depth,
                )
                es.append(r.values["sigma_s"] / truth[0] - 1)
                et.append(r.values["sigma_t"] / truth[1] - 1)
                ws.append(r.timings["solve"])
            row = dict(
                size=size,
                spp=spp,
                max_depth=depth,
                rms_err_s=float(np.sqrt(np.mean(np.square(es)))),
                rms_err_t=float(np.sqrt(np.mean(np.square(et)))),
                mean_err_s=float(np.mean(es)),
                mean_err_t=float(np.mean(et)),
                wall_s=float(np.median(ws)),
                keys=args.sweep_keys,
            )
            rows.append(row)
            print(
                f"{size:3d}px {spp:4d} spp depth {depth:2d}: sigma_s rms {row['rms_err_s']:6.1%} "
                f"sigma_t rms {row['rms_err_t']:6.1%} {row['wall_s']:6.1f} s",
                flush=True,
            )
            io.write_json(args.out / "fit_fog_sweep.json", dict(config=vars_of(args), rows=rows, commit=head_commit()))
    return rows


def provenance(args, data: dict, part: str) -> str:
    size = "" if args.size == 32 else f" --size {args.size}"
    return (
        f"Command: `python experiments/fit_fog.py --part {part}{size}` (`--report-only` rewrites this file "
        f"from the JSON); commit {stored_commit(data, Path(args.out) / f'fit_fog_{part}.json')}."
    )


def report_recovery(rows, args, data: dict) -> str:
    md = [
        "# Does each solver recover sigma_s and sigma_t from 5x-off starts, within its error bars?",
        "",
        f"{args.size}x{args.size} targets rendered at {args.target_spp} spp, max_depth {args.target_depth}; "
        "starts with both coefficients 5x too large or too small.",
        "",
        provenance(args, data, "recovery"),
        "",
        "| truth | start | solver | sigma_s error | sigma_t error | error / reported error | iterations | renders | "
        "solve s | compile s | first within 1% (iter / s) | settled |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = f"{r['first_1pct_iteration']} / {r['first_1pct_s']:.1f}" if r["first_1pct_iteration"] else "never"
        md.append(
            f"| {r['truth']} | {r['start']} | {r['solver']} | {r['err_s']:+.2%} | {r['err_t']:+.2%} | "
            f"{r['z_s']:+.1f} / {r['z_t']:+.1f} | {r['iterations']} | {r['renders']} | {r['wall_s']:.1f} | "
            f"{r['compile_s']:.1f} | {first} | {'yes' if r['settled_1pct'] else 'no'} |"
        )
    parts = []
    for solver in dict.fromkeys(r["solver"] for r in rows):
        rs = [r for r in rows if r["solver"] == solver]
        close = sum(max(abs(r["err_s"]), abs(r["err_t"])) <= 0.02 for r in rs)
        part = f"`{solver}` ends within 2% in {close} of {len(rs)} fits"
        if solver == "gn":  # the baselines' error bars are not calibrated
            within = sum(max(abs(r["z_s"]), abs(r["z_t"])) <= 3 for r in rs)
            part += f", within 3 of its reported errors in {within}"
        parts.append(part)
    md += ["", "Conclusion: " + "; ".join(parts) + "."]
    return "\n".join(md) + "\n"


def report_sweep(rows, args, data: dict) -> str:
    md = [
        "# How do the fit's image size, spp and max_depth trade error against time?",
        "",
        f"cornell_fog, {args.solvers[0]}, start 5x too dense, {args.sweep_keys} keys, at most {args.max_steps} steps.",
        "",
        provenance(args, data, "sweep"),
        "",
        "| size | spp | max_depth | RMS error sigma_s | RMS error sigma_t | mean error sigma_s | mean error sigma_t "
        "| wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['size']} | {r['spp']} | {r['max_depth']} | {r['rms_err_s']:.1%} | {r['rms_err_t']:.1%} | "
            f"{r['mean_err_s']:+.1%} | {r['mean_err_t']:+.1%} | {r['wall_s']:.1f} |"
        )
    good = [r for r in rows if max(r["rms_err_s"], r["rms_err_t"]) <= 0.01]
    if good:
        r = min(good, key=lambda r: r["wall_s"])
        md += [
            "",
            f"Conclusion: the quickest setting with both RMS errors within 1% is {r['size']}x{r['size']}, "
            f"{r['spp']} spp, max_depth {r['max_depth']} ({r['wall_s']:.1f} s).",
        ]
    else:
        md += ["", "Conclusion: no setting has both RMS errors within 1%."]
    return "\n".join(md) + "\n"


def plot(rows, args, part):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if part == "recovery":
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        solvers = list(dict.fromkeys(r["solver"] for r in rows))
        labels = list(dict.fromkeys(f"{r['truth']}\n{r['start']}" for r in rows))
        for ax, key, title in ((axes[0], "err_s", "sigma_s"), (axes[1], "err_t", "sigma_t")):
            for j, s in enumerate(solvers):
                xs = [
                    labels.index(f"{r['truth']}\n{r['start']}") + 0.18 * (j - len(solvers) / 2)
                    for r in rows
                    if r["solver"] == s
                ]
                ys = [abs(r[key]) for r in rows if r["solver"] == s]
                ax.bar(xs, ys, width=0.18, label=s)
            ax.axhline(0.01, color="k", ls="--", lw=1, label="1%")
            ax.set(yscale="log", ylabel="|relative error|", title=f"final error of {title}")
            ax.set_xticks(range(len(labels)), labels, fontsize=7)
        axes[0].legend(fontsize=8)
    else:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, key, title in ((axes[0], "rms_err_s", "sigma_s"), (axes[1], "rms_err_t", "sigma_t")):
            for size in sorted({r["size"] for r in rows}):
                rs = [r for r in rows if r["size"] == size]
                ax.scatter([r["wall_s"] for r in rs], [r[key] for r in rs], label=f"{size}x{size}")
                for r in rs:
                    ax.annotate(f"{r['spp']}/{r['max_depth']}", (r["wall_s"], r[key]), fontsize=6)
            ax.set(
                xscale="log",
                yscale="log",
                xlabel="fit wall time (s, compile excluded)",
                ylabel="RMS relative error",
                title=f"{title} (labels: spp/max_depth)",
            )
            ax.axhline(0.01, color="k", ls="--", lw=1)
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    with io.atomic_path(args.out / f"fit_fog_{part}.png") as p:
        fig.savefig(p, dpi=110, format="png")
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        data = json.loads((args.out / f"fit_fog_{args.part}.json").read_text())
        rows = data["rows"]
        args = argparse.Namespace(**{**data["config"], "out": args.out, "part": args.part})
    else:
        rows = recovery(args) if args.part == "recovery" else sweep(args)
        data = dict(commit=head_commit())
    text = (report_recovery if args.part == "recovery" else report_sweep)(rows, args, data)
    with io.atomic_path(args.out / f"fit_fog_{args.part}.md") as p:
        Path(p).write_text(text)
    plot(rows, args, args.part)
    print(text)


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
