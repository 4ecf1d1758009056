"""Which render settings make the default fit finish soonest, compilation included?

    python experiments/fit_settings.py                      # cornell_fog 64x64, 3 keys per setting (~15 min)
    python experiments/fit_settings.py --configs eq,ff --keys 2

Each setting runs in its own process (so its compilation is measured cold, with
the persistent cache off): one fit per key from a start 3x off (sigma_s 1.5e-3,
sigma_t 3e-3; the truth is 0.8e-3, 1e-3) to ``tol`` 0.005, recording after every
iteration the time since the fit began, the estimate and its relative Monte Carlo
error.  For each tolerance (2%, 1%, 0.5%) the table gives the median over keys of
the time to the first iteration that met it (averaging begun, at least 8
iterates, the window not drifting: the fit's own stopping rule) and the error of the estimate there, next to the
program's trace,
lower and compile seconds and one iteration's cost.  The target is the cached
4096-spp, depth-64 render of ``experiments/bench.py``.

Writes ``--out/fit_settings.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

CONFIGS = {
    "ff": dict(estimator="freeflight"),
    "eq": dict(estimator="equiangular"),
    "ffeq": dict(estimator="freeflight+equiangular"),
    "eq-rr4": dict(estimator="equiangular", rr_depth=4),
    "eq-rr4-d64": dict(estimator="equiangular", rr_depth=4, max_depth=64),
    "eq-rr8-d64": dict(estimator="equiangular", rr_depth=8, max_depth=64),
    "eq-rr2-d64": dict(estimator="equiangular", rr_depth=2, max_depth=64),
    "eq-d16": dict(estimator="equiangular", max_depth=16),
    "eq-spp2": dict(estimator="equiangular", spp=2),
    "eq-spp8": dict(estimator="equiangular", spp=8),
    "eq-thin6": dict(estimator="equiangular", thin_depth=6),
    "eq-thin6-1": dict(estimator="equiangular", thin_depth=6, thin_levels=1),
    "eq-thin4-1": dict(estimator="equiangular", thin_depth=4, thin_levels=1),
    "eq-thin8-1": dict(estimator="equiangular", thin_depth=8, thin_levels=1),
    "eq-thin4": dict(estimator="equiangular", thin_depth=4),
    "eq-strat": dict(estimator="equiangular", sampler="stratified"),
}
TOLS = (0.02, 0.01, 0.005)
TRUTH = {"sigma_s": 0.8e-3, "sigma_t": 1e-3}
START = {"sigma_s": 1.5e-3, "sigma_t": 3e-3}


def run_one(name, keys, size, max_steps):
    import jax
    from bench import fit_target

    import jaxvpt
    from jaxvpt.fitting import FitConfig

    scene = jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml", width=size, height=size)
    target = fit_target(scene, size)
    config = FitConfig(**CONFIGS[name])
    min_average = jaxvpt.StochasticGaussNewton().min_average
    rows = []
    for k in keys:
        trace = []
        t0 = time.perf_counter()

        def cb(info, trace=trace, t0=t0):
            stops = not info["drifting"] and info["averaged"] >= min_average  # the fit's own stopping rule
            trace.append((time.perf_counter() - t0, info["estimate"], info["stderr"] if stops else None))

        r = jaxvpt.fit(
            scene, target, init=START, config=config, key=jax.random.key(k), max_steps=max_steps, callback=cb
        )
        first = {}
        for tol in TOLS:
            for t, est, se in trace:
                if se and all(se[p] <= tol * abs(est[p]) for p in r.params):
                    first[str(tol)] = dict(time=t, error={p: est[p] / TRUTH[p] - 1 for p in r.params})
                    break
        per_it = [b[0] - a[0] for a, b in zip(trace[8:], trace[9:])]
        rows.append(
            dict(
                key=k,
                iterations=r.iterations,
                result=r.result,
                timings=r.timings,
                first=first,
                s_per_iteration=statistics.median(per_it) if per_it else None,
                error={p: r.values[p] / TRUTH[p] - 1 for p in r.params},
                step_sd=r.step_sd,
                pairs=r.pairs,
            )
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--keys", type=int, default=3)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--max-steps", type=int, default=256)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--merge", action="store_true", help="keep the other settings' rows of the existing results")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    keys = list(range(1, a.keys + 1))
    if a.one:
        print(json.dumps(run_one(a.one, keys, a.size, a.max_steps)))
        return
    old = a.out / "fit_settings.json"
    results = json.loads(old.read_text()) if a.merge and old.exists() else {}
    for name in a.configs.split(","):
        env = {**os.environ, "JAXVPT_CACHE_DIR": "off"}
        out = subprocess.run(
            [
                sys.executable,
                __file__,
                "--one",
                name,
                "--keys",
                str(a.keys),
                "--size",
                str(a.size),
                "--max-steps",
                str(a.max_steps),
            ],
            capture_output=True,
            text=True,
            env=env,
            check=True,
        )
        results[name] = [dict(r, commit=head_commit()) for r in json.loads(out.stdout.strip().splitlines()[-1])]
        print(summary_line(name, results[name]), flush=True)
    write(results, a)


def _median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def summary(rows):
    t0 = rows[0]["timings"]
    out = dict(
        trace=t0["trace"] + t0["lower"],
        compile=t0["compile"],
        s_per_iteration=_median(r["s_per_iteration"] for r in rows),
    )
    for tol in TOLS:
        hits = [r["first"].get(str(tol)) for r in rows]
        out[f"time_{tol}"] = _median(h["time"] if h else None for h in hits)
        out[f"met_{tol}"] = sum(h is not None for h in hits)
        out[f"rms_{tol}"] = {
            p: (statistics.fmean([h["error"][p] ** 2 for h in hits if h]) ** 0.5 if any(hits) else None)
            for p in ("sigma_s", "sigma_t")
        }
    return out


def summary_line(name, rows):
    s = summary(rows)
    parts = [
        f"{name:12s} trace {s['trace']:5.2f} s  compile {s['compile']:5.2f} s  {s['s_per_iteration'] or 0:.3f} s/it"
    ]
    for tol in TOLS:
        t = s[f"time_{tol}"]
        parts.append(f"{tol:.1%}: " + ("-" if t is None else f"{t:5.1f} s"))
    return "  ".join(parts)


def fmt(x, f):
    return "-" if x is None else format(x, f)


def conclusion(results) -> list[str]:
    """The fastest setting to each tolerance, compilation included (cold) and excluded (warm)."""
    lines = []
    for t in TOLS:

        def total(name, cold, t=t):
            s = summary(results[name])
            if s[f"time_{t}"] is None or s[f"met_{t}"] < len(results[name]):
                return float("inf")
            return s[f"time_{t}"] + (s["trace"] + s["compile"] if cold else 0.0)

        def ties(best, c, t=t):  # settings within 5% of the best (one run: closer than that is noise)
            near = [n for n in results if n != best and total(n, c) <= 1.05 * total(best, c)]
            return f", tied within 5% with {', '.join(f'`{n}`' for n in near)}" if near else ""

        cold, warm = (min(results, key=lambda n: total(n, c)) for c in (True, False))
        lines.append(
            f"- to {t:.1%}: soonest from a cold start `{cold}` ({total(cold, True):.1f} s of tracing, "
            f"compiling and solving{ties(cold, True)}); with the step compiled already `{warm}` "
            f"({total(warm, False):.1f} s{ties(warm, False)})"
        )
    return lines


def write(results, a):
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fit_settings.json").write_text(json.dumps(results, indent=2) + "\n")
    commits = sorted({r.get("commit", "unknown") for rows in results.values() for r in rows})
    lines = [
        "# Which render settings finish the default fit soonest?",
        "",
        f"Default fit of cornell_fog at {a.size}x{a.size} from a start 3x off (sigma_s 1.5e-3, sigma_t 3e-3; "
        f"truth 0.8e-3, 1e-3), {a.keys} keys per setting, each setting in a fresh process with the compilation "
        "cache off. Times are medians over keys, from the fit's first iteration (solve only); tracing and "
        "compilation are listed apart.",
        "",
        f"Command: `python experiments/fit_settings.py` (`--merge --configs A,B` reruns some rows); "
        f"commit(s) {', '.join(commits)}; {platform.machine()}, {os.cpu_count()} cores, jax "
        f"{importlib.metadata.version('jax')}.",
        "",
        "| setting | trace+lower s | compile s | s / iteration | "
        + " | ".join(f"to {t:.1%} s (met) | RMS error there sigma_s / sigma_t" for t in TOLS)
        + " |",
        "|---|---|---|---|" + "---|---|" * len(TOLS),
    ]
    for name, rows in results.items():
        s = summary(rows)
        cells = [name, fmt(s["trace"], ".2f"), fmt(s["compile"], ".2f"), fmt(s["s_per_iteration"], ".3f")]
        for t in TOLS:
            rms = s[f"rms_{t}"]
            cells += [
                f"{fmt(s[f'time_{t}'], '.1f')} ({s[f'met_{t}']}/{len(rows)})",
                f"{fmt(rms['sigma_s'], '.2%')} / {fmt(rms['sigma_t'], '.2%')}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Settings: " + "; ".join(f"{n}: {CONFIGS[n]}" for n in results), "", "Conclusion:", ""]
    lines += conclusion(results)
    (a.out / "fit_settings.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, rows in results.items():
        s = summary(rows)
        xs = [s["trace"] + s["compile"] + (s[f"time_{t}"] or float("nan")) for t in TOLS]
        ax.plot(xs, [100 * t for t in TOLS], "o-", label=name)
    ax.set_xlabel("trace + compile + solve to the tolerance, s (median over keys)")
    ax.set_ylabel("Monte Carlo error reached, %")
    ax.set_title(f"cornell_fog {a.size}x{a.size}: what each setting costs", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "fit_settings.png", dpi=110)


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
