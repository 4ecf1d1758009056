"""Is the default fit unbiased, and are its error bars right?  Many keys, one target (or one per key).

    python experiments/fit_bias.py --size 32 --max-depth 24 --keys 12 --target-per-key   # (~10 min on 2 cores)

The target is rendered at ``--target-spp`` with the fit's own max_depth (so
depth truncation cannot bias anything); with ``--target-per-key`` every key
gets its own independent target, so that the target's noise is part of the
spread rather than a shift shared by every fit (the sound test; one shared
target is the default for speed).  Then ``jaxvpt.fit`` (the default
``StochasticGaussNewton`` with ``tol = 0``) starts at the truth with
``--keys`` different keys and runs ``--max-steps`` iterations.  Printed: each fit's relative error with its
reported error
(``total_stderr``), Monte Carlo error and GN standard error, then the mean
error over keys with its standard error (an unbiased fit gives a mean within
about 2 of them of 0) and the spread of the errors next to the mean reported
error (calibrated error bars: about equal; the RMS of error / reported error
near 1).
Writes ``--out/fit_bias.{json,md}`` (other scenes: ``fit_bias_SCENE.*``; other
sizes than 16: ``..._SIZE.*``).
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
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.fitting import FitConfig, image_solver  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="cornell_fog")
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--spp", type=int, default=None, help="fit spp (default: jaxvpt.fit's)")
    p.add_argument("--target-spp", type=int, default=16384)
    p.add_argument("--keys", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=64)
    p.add_argument(
        "--target-per-key",
        action="store_true",
        help="render an independent target for every key (then the target's own noise is part of "
        "the spread, not a bias shared by every key)",
    )
    p.add_argument(
        "--target-estimator",
        default=None,
        help="the targets' estimator (default: the scene's); the fit's own, e.g. equiangular, tells a "
        "bias of the solver from a disagreement of two estimators",
    )
    p.add_argument("--first-key", type=int, default=0, help="the first key's index (more keys for a stored run)")
    p.add_argument(
        "--merge",
        action="store_true",
        help="add these fits to the stored ones of the same settings (use a new --first-key)",
    )
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    scene = jaxvpt.load_scene(
        HERE.parent / "scenes" / f"{a.scene}.toml", width=a.size, height=a.size, max_depth=a.max_depth
    )
    truth = {"sigma_s": float(scene.medium.sigma_s), "sigma_t": float(scene.medium.sigma_t)}

    def make_target(k):
        return np.asarray(
            jaxvpt.render(scene, key=jax.random.key(2024 + k), spp=a.target_spp, estimator=a.target_estimator)
        )

    config = FitConfig(**{k: v for k, v in (("spp", a.spp), ("max_depth", a.max_depth)) if v is not None})
    target = make_target(0)
    name = (
        "fit_bias"
        + ("" if a.scene == "cornell_fog" else f"_{a.scene}")
        + ("" if a.size == 16 else f"_{a.size}")
        + ("" if a.target_estimator is None else f"_target_{a.target_estimator}")
    )
    stored = json.loads((a.out / (name + ".json")).read_text()) if a.merge else None
    rows = list(stored["fits"]) if stored else []
    for k in range(a.first_key, a.first_key + a.keys):
        if a.target_per_key and k:
            target = make_target(k)
        r = jaxvpt.fit(
            scene,
            target,
            init=truth,
            solver=image_solver(tol=0.0),
            config=config,
            max_steps=a.max_steps,
            key=jax.random.key(100 + k),
        )
        row = {
            q: dict(
                err=r.values[q] / truth[q] - 1,
                mc=r.mc_stderr[q] / truth[q],
                gn=r.stderr[q] / truth[q],
                total=r.total_stderr[q] / truth[q],
            )
            for q in r.params
        }
        rows.append(dict(row, key=k))
        print(
            f"key {k}: "
            + "  ".join(
                f"{q} {v['err']:+.2%} (total {v['total']:.2%}; MC {v['mc']:.2%}, GN {v['gn']:.2%})"
                for q, v in row.items()
            ),
            flush=True,
        )
    summary = {}
    for q in truth:
        e = np.array([r[q]["err"] for r in rows])
        bars = np.array([r[q]["total"] for r in rows])
        mc = np.array([r[q]["mc"] for r in rows])
        summary[q] = dict(
            mean_err=float(e.mean()),
            se_mean=float(e.std(ddof=1) / np.sqrt(len(e))),
            spread=float(e.std(ddof=1)),
            mean_reported=float(bars.mean()),
            mean_mc=float(mc.mean()),
            z_rms=float(np.sqrt(np.mean((e / bars) ** 2))),
        )
        s = summary[q]
        print(
            f"{q}: mean error {s['mean_err']:+.2%} +- {s['se_mean']:.2%} over {len(e)} keys; spread "
            f"{s['spread']:.2%} against a mean reported error of {s['mean_reported']:.2%} (its Monte Carlo part "
            f"{s['mean_mc']:.2%}); RMS of error / reported error {s['z_rms']:.2f}"
        )
    a.out.mkdir(parents=True, exist_ok=True)
    runs = (
        (stored.get("runs") or [dict(command=stored.get("command", "?"), commit=stored.get("commit", "?"))])
        if stored
        else []
    )
    runs.append(
        dict(
            command="python experiments/fit_bias.py " + " ".join(sys.argv[1:] if argv is None else argv),
            commit=head_commit(),
        )
    )
    (a.out / (name + ".json")).write_text(
        json.dumps(
            dict(config={k: str(v) for k, v in vars(a).items()}, fits=rows, summary=summary, runs=runs), indent=2
        )
        + "\n"
    )
    (a.out / (name + ".md")).write_text(markdown(a, runs, summary, len(rows)))


def markdown(a, runs, summary, keys: int) -> str:
    lines = [
        "# Is the default fit unbiased, and are its error bars right?",
        "",
        f"{a.scene} at {a.size}x{a.size}, max_depth {a.max_depth}; {keys} fits from the truth with different keys, "
        f"{a.max_steps} iterations each, "
        + ("each against its own" if a.target_per_key else "all against one")
        + f" {a.target_spp}-spp target rendered at the fit's depth"
        + ("" if a.target_estimator is None else f" with the {a.target_estimator} estimator")
        + ".",
        "",
        "Command: " + "; then ".join(f"`{r['command'].strip()}` (commit {r['commit']})" for r in runs) + ".",
        "",
        "| value | mean error | its standard error | spread of errors | mean reported error "
        "(its Monte Carlo part) | RMS of error / reported error |",
        "|---|---|---|---|---|---|",
    ]
    for q, s in summary.items():
        lines.append(
            f"| {q} | {s['mean_err']:+.2%} | {s['se_mean']:.2%} | {s['spread']:.2%} | "
            f"{s['mean_reported']:.2%} ({s['mean_mc']:.2%}) | {s['z_rms']:.2f} |"
        )
    z = {q: s["mean_err"] / s["se_mean"] for q, s in summary.items() if s["se_mean"] > 0}
    lines += [
        "",
        "Conclusion: the mean error is "
        + ", ".join(f"{v:+.1f} of its standard errors for {q}" for q, v in z.items())
        + " (an unbiased fit: within about 2); the RMS of error / reported error is "
        + ", ".join(f"{s['z_rms']:.2f} for {q}" for q, s in summary.items())
        + " (calibrated error bars: about 1). "
        + verdict(summary, z),
        "",
    ]
    return "\n".join(lines)


def verdict(summary, z) -> str:
    worst = max((abs(v) for v in z.values()), default=0.0)
    size = ", ".join(f"{summary[q]['mean_err'] / summary[q]['mean_reported']:+.1f} for {q}" for q in z)
    if worst > 3:
        return f"So the fit is biased: its mean error is this many of one fit's reported errors: {size}."
    if worst > 2:
        return f"A bias is possible (mean error over one fit's reported error: {size}); more keys would tell."
    return "No bias is detectable at this number of keys."


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
