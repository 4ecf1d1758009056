"""Is the default fit unbiased, and are its error bars right?  Many keys, each with its own target.

    python experiments/fit_bias.py --kind grey --keys 48 --target-spp 16384 --truth-steps 128 --tol 0.003

Every key renders an independent target (free flight, the fit's max_depth,
``--target-spp``) and fits it twice, by two protocols:

* ``truth``: from the true values, a fixed ``--truth-steps`` iterations
  (``tol = 0``): the solver's stationary behaviour, no stopping rule;
* ``start``: from a start 2x too dense in sigma (g 0.3, exposure 1 where
  fitted) with the default stopping rule at ``--tol`` (the default solver's
  tolerance unless given) and at most ``--max-steps`` iterations.

``--kind``: ``grey`` (cornell_fog; sigma_s, sigma_t), ``hg`` (droplet_fog,
g = 0.7; sigma_s, sigma_t, g), ``rgb`` (haze_rgb; sigma_s and sigma_t per
channel), ``exposure`` (cornell_fog photographed at exposure 0.6; sigma_s,
sigma_t, exposure) or ``dense`` (optical depth 7.3 along the camera's central ray).

Per protocol and value: the mean error over keys with its standard error (an
unbiased fit: within about 2 of 0), the spread next to the mean reported
error, and the RMS of error / reported error (calibrated error bars: about
1).  Errors are relative (g: absolute).  Writes
``--out/fit_bias_KIND_SIZE.{json,md}`` (``..._dDEPTH`` at
another max_depth than 24) after every key, so an interrupted run
keeps its fits; ``--first-key K --merge`` adds keys to a stored run;
``--report-only`` rewrites the table of a stored run.

``--shared-target``: every key fits the first key's target, so the target's
noise is one offset common to all fits and the spread of their errors is the
fits' Monte Carlo error alone: the table then adds the RMS of (error - mean
error) / the reported Monte Carlo part (calibrated: about 1).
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
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.fitting import FitConfig, image_solver  # noqa: E402

EXPOSURE = 0.6  # the ``exposure`` kind's target is the scene's image times this
KINDS = {  # scene, fitted values
    "grey": ("cornell_fog", ("sigma_s", "sigma_t")),
    "hg": ("droplet_fog", ("sigma_s", "sigma_t", "g")),
    "rgb": ("haze_rgb", ("sigma_s", "sigma_t")),
    "exposure": ("cornell_fog", ("sigma_s", "sigma_t", "exposure")),
    "dense": ("dense", ("sigma_s", "sigma_t")),
}
PROTOCOLS = ("truth", "start")


def truth_of(kind: str, scene) -> dict:
    m = scene.medium
    t = {"sigma_s": np.asarray(m.sigma_s, np.float64), "sigma_t": np.asarray(m.sigma_t, np.float64)}
    if kind == "hg":
        t["g"] = np.asarray(m.g, np.float64)
    if kind == "exposure":
        t["exposure"] = np.asarray(EXPOSURE)
    return t


def start_of(truth: dict) -> dict:
    """The ``start`` protocol's start: sigma 2x too dense, g 0.3, exposure 1."""
    out = {q: 2.0 * v for q, v in truth.items() if q.startswith("sigma")}
    return out | ({"g": 0.3} if "g" in truth else {}) | ({"exposure": 1.0} if "exposure" in truth else {})


def plain(v):
    return v.tolist() if np.ndim(v) else float(v)


def errors(q: str, value, truth) -> np.ndarray:
    """Relative error (g: absolute), one per channel."""
    v, t = np.ravel(np.asarray(value, np.float64)), np.ravel(truth)
    return v - t if q == "g" else v / t - 1.0


def fit_row(r, truth: dict, wall: float) -> dict:
    row = dict(iterations=r.iterations, result=r.result, wall_s=wall, pairs=r.pairs, values={})
    for q in r.params:
        scale = np.ones_like(np.ravel(truth[q])) if q == "g" else np.ravel(truth[q])
        row["values"][q] = dict(
            err=errors(q, r.values[q], truth[q]).tolist(),
            total=(np.ravel(r.total_stderr[q]) / scale).tolist(),
            mc=(np.ravel(r.mc_stderr[q] if r.mc_stderr else np.inf) / scale).tolist(),  # (none before averaging)
            gn=(np.ravel(r.stderr[q]) / scale).tolist(),
        )
    return row


def mc_rms(e, mc):
    """With a shared target: the RMS of the errors' spread about their mean against the Monte
    Carlo part, over the fits that report one (a window of fewer than 3 rows reports none)."""
    ok = np.all(np.isfinite(mc), 1)
    n = int(ok.sum())
    if n < 2:
        return np.full(e.shape[1], np.nan)
    d = e[ok] - e[ok].mean(0)
    return np.sqrt(np.sum((d / mc[ok]) ** 2, 0) / (n - 1))


def summarise(rows: list) -> dict:
    """Per value (and channel): mean error, its standard error, spread, mean reported error, RMS z."""
    out = {}
    for q in rows[0]["values"]:
        e = np.array([r["values"][q]["err"] for r in rows])  # (keys, channels)
        bars = np.array([r["values"][q]["total"] for r in rows])
        mc = np.array([r["values"][q]["mc"] for r in rows])
        n = len(rows)
        se = e.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.full(e.shape[1], np.inf)
        out[q] = dict(
            mean_err=e.mean(0).tolist(),
            se_mean=se.tolist(),
            z_mean=(e.mean(0) / se).tolist(),
            spread=(e.std(0, ddof=1) if n > 1 else np.zeros(e.shape[1])).tolist(),
            mean_reported=bars.mean(0).tolist(),
            mean_mc=mc.mean(0).tolist(),
            z_rms=np.sqrt(np.mean((e / bars) ** 2, 0)).tolist(),
            z_mc_rms=mc_rms(e, mc).tolist(),
        )
    its = [r["iterations"] for r in rows]
    return dict(
        values=out,
        keys=len(rows),
        converged=sum(r["result"] == "successful" for r in rows),
        median_iterations=float(np.median(its)),
        max_iterations=int(max(its)),
        median_wall_s=float(np.median([r["wall_s"] for r in rows])),
    )


def setting(v: str):
    """A solver setting from the command line: an int, a float, or else the word itself."""
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return v


def shown(v) -> str:
    return v if isinstance(v, str) else f"{v:g}"


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kind", choices=sorted(KINDS), default="grey")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--max-depth", type=int, default=24)
    p.add_argument("--spp", type=int, default=None, help="fit spp (default: jaxvpt.fit's)")
    p.add_argument("--target-spp", type=int, default=16384)
    p.add_argument("--keys", type=int, default=8)
    p.add_argument("--first-key", type=int, default=0, help="the first key's index (more keys for a stored run)")
    p.add_argument("--merge", action="store_true", help="add these keys' fits to the stored run of the same kind")
    p.add_argument("--protocols", default=",".join(PROTOCOLS), help="comma-separated: truth, start")
    p.add_argument("--truth-steps", type=int, default=64, help="iterations of the truth protocol")
    p.add_argument("--tol", type=float, default=None, help="the start protocol's tolerance (default: the solver's)")
    p.add_argument(
        "--max-steps", type=int, default=None, help="the start protocol's iterations at most (default: jaxvpt.fit's)"
    )
    p.add_argument(
        "--solver",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a setting of the solver for both protocols, e.g. step_noise=1 (never damp), max_pairs=32 or "
        "average=iterates",
    )
    p.add_argument("--shared-target", action="store_true",
                   help="every key fits the first key's target (checks the Monte Carlo part of the error bars)")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the table from the stored run of the same arguments (no fits)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    a.protocols = tuple(x for x in a.protocols.split(",") if x)
    if any("=" not in item for item in a.solver):
        p.error("--solver: NAME=VALUE, e.g. max_pairs=32 or average=iterates")
    a.settings = {k: setting(v) for k, v in (item.split("=", 1) for item in a.solver)}
    if not set(a.protocols) <= set(PROTOCOLS):
        p.error(f"--protocols: each of {', '.join(PROTOCOLS)}")
    return a


def main(argv=None):
    a = parse(argv)
    scene_name, params = KINDS[a.kind]
    scene = jaxvpt.load_scene(scene_name, width=a.size, height=a.size, max_depth=a.max_depth)
    truth = truth_of(a.kind, scene)
    config = FitConfig(**{k: v for k, v in (("spp", a.spp), ("max_depth", a.max_depth)) if v is not None})
    gain = EXPOSURE if a.kind == "exposure" else 1.0
    path = a.out / (
        f"fit_bias_{a.kind}_{a.size}"
        + ("" if a.max_depth == 24 else f"_d{a.max_depth}")
        + "".join(f"_{k}_{shown(v)}" for k, v in a.settings.items())
        + ("" if set(a.protocols) == set(PROTOCOLS) else "_" + "_".join(a.protocols))
        + ("_shared" if a.shared_target else "")
        + ".json"
    )
    stored = json.loads(path.read_text()) if a.merge or a.report_only else None
    if a.report_only:
        return write(a, path, stored["truth"], stored["fits"], stored["runs"])
    rows = {q: list(stored["fits"].get(q, [])) for q in a.protocols} if stored else {q: [] for q in a.protocols}
    runs = (stored or {}).get("runs", []) + [
        dict(
            command="python experiments/fit_bias.py " + " ".join(sys.argv[1:] if argv is None else argv),
            commit=head_commit(),
        )
    ]
    extra = a.settings
    solvers = {
        "truth": image_solver(params, tol=0.0, **extra),
        "start": image_solver(params, **extra) if a.tol is None else image_solver(params, tol=a.tol, **extra),
    }
    a.out.mkdir(parents=True, exist_ok=True)
    target = None
    for k in range(a.first_key, a.first_key + a.keys):
        if target is None or not a.shared_target:
            target = gain * np.asarray(
                jaxvpt.render(scene, key=jax.random.key(2024 + k), spp=a.target_spp, estimator="freeflight")
            )
        for proto in a.protocols:
            init = {q: plain(v) for q, v in truth.items()} if proto == "truth" else start_of(truth)
            t0 = time.perf_counter()
            r = jaxvpt.fit(
                scene,
                target,
                params=params,
                init=init,
                solver=solvers[proto],
                config=config,
                max_steps=a.truth_steps if proto == "truth" else a.max_steps,
                key=jax.random.key((100 if proto == "truth" else 5000) + k),
            )
            row = dict(fit_row(r, truth, time.perf_counter() - t0), key=k)
            rows[proto].append(row)
            print(
                f"key {k} {proto}: "
                + "  ".join(
                    f"{q} "
                    + "/".join(f"{e:+.2%}" if q != "g" else f"{e:+.4f}" for e in v["err"])
                    + " ("
                    + "/".join(f"{t:.2%}" if q != "g" else f"{t:.4f}" for t in v["total"])
                    + ")"
                    for q, v in row["values"].items()
                )
                + f"  {r.iterations} it, {r.result}",
                flush=True,
            )
        write(a, path, truth, rows, runs)
    for proto, s in ((q, summarise(rs)) for q, rs in rows.items() if rs):
        for q, v in s["values"].items():
            print(
                f"{proto} {q}: mean error "
                + "/".join(f"{m:+.3%} +- {e:.3%}" for m, e in zip(v["mean_err"], v["se_mean"]))
                + "; RMS error / reported "
                + "/".join(f"{z:.2f}" for z in v["z_rms"])
            )


def write(a, path: Path, truth: dict, rows: dict, runs: list):
    summary = {q: summarise(rs) for q, rs in rows.items() if rs}
    doc = dict(
        kind=a.kind,
        config={k: str(v) for k, v in vars(a).items()},
        truth={q: plain(v) for q, v in truth.items()},
        fits=rows,
        summary=summary,
        runs=runs,
    )
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)  # (a run stopped mid-write keeps the previous file)
    path.with_suffix(".md").write_text(markdown(a, summary, runs, truth))


LABELS = {"sigma_s": "sigma_s", "sigma_t": "sigma_t", "g": "g (absolute)", "exposure": "exposure"}


def protocols_text(a, params, truth: dict) -> str:
    """What the run's protocols did, in words."""
    text = {
        "truth": f"`truth` (from the true values, {a.truth_steps} iterations, tol 0)",
        "start": f"`start` (from sigma 2x too dense{', g 0.3' if 'g' in truth else ''}"
        f"{', exposure 1' if 'exposure' in truth else ''}; the default stopping rule at tol "
        f"{a.tol if a.tol is not None else image_solver().tol}, at most {a.max_steps or FitConfig().steps(params)} "
        "iterations)",
    }
    parts = [text[p] for p in a.protocols]
    return ("by two protocols: " + " and ".join(parts)) if len(parts) > 1 else "by the protocol " + parts[0]


def markdown(a, summary: dict, runs: list, truth: dict) -> str:
    scene_name, params = KINDS[a.kind]
    lines = [
        f"# Is the fit unbiased, and are its error bars right? ({a.kind})",
        "",
        f"{scene_name} at {a.size}x{a.size}, max_depth {a.max_depth}"
        + (f", photographed at exposure {EXPOSURE}" if a.kind == "exposure" else "")
        + f"; fitted: {', '.join(params)}. "
        + (f"Every key fits the same {a.target_spp}-spp free-flight target (key {a.first_key}'s), "
           if a.shared_target else f"Every key fits its own {a.target_spp}-spp free-flight target, ")
        + protocols_text(a, params, truth)
        + "".join(f"; the solver's {k} {shown(v)}" for k, v in a.settings.items())
        + ". Errors are relative (g: absolute); channels r/g/b.",
        "",
        "Command: " + "; then ".join(f"`{r['command'].strip()}` (commit {r['commit']})" for r in runs) + ".",
        "",
        "| protocol | value | mean error | its standard error | mean / its standard error | spread of errors "
        "| mean reported error (its Monte Carlo part) | RMS of error / reported error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    pct = lambda q, x: f"{x:+.4f}" if q == "g" else f"{x:+.3%}"  # noqa: E731
    mag = lambda q, x: f"{x:.4f}" if q == "g" else f"{x:.3%}"  # noqa: E731
    for proto, s in summary.items():
        for q, v in s["values"].items():
            j = lambda key, f, q=q, v=v: "/".join(f(q, x) for x in v[key])  # noqa: E731
            lines.append(
                f"| {proto} | {LABELS[q]} | {j('mean_err', pct)} | {j('se_mean', mag)} | "
                f"{'/'.join(f'{z:+.1f}' for z in v['z_mean'])} | {j('spread', mag)} | {j('mean_reported', mag)} "
                f"({j('mean_mc', mag)}) | {'/'.join(f'{z:.2f}' for z in v['z_rms'])} |"
            )
    lines += [
        "",
        "| protocol | keys | reached the tolerance | median iterations | most iterations | median wall s |",
        "|---|---|---|---|---|---|",
    ]
    for proto, s in summary.items():
        lines.append(
            f"| {proto} | {s['keys']} | {s['converged'] if proto == 'start' else '(fixed iterations)'} | "
            f"{s['median_iterations']:.0f} | {s['max_iterations']} | {s['median_wall_s']:.1f} |"
        )
    if a.shared_target:
        lines += ["", "The keys share one target, so the spread of their errors is the fits' Monte Carlo error "
                  "alone. RMS of (error - mean error) / the reported Monte Carlo part, over the fits that report "
                  "one (calibrated: about 1): "
                  + "; ".join(f"{proto} " + ", ".join(f"{LABELS[q]} " + "/".join(f"{z:.2f}" for z in v["z_mc_rms"])
                                                      for q, v in s["values"].items())
                              for proto, s in summary.items()) + "."]
    lines += ["", verdict(summary), ""]
    return "\n".join(lines)


def verdict(summary: dict) -> str:
    out = []
    for proto, s in summary.items():
        zs = [abs(z) for v in s["values"].values() for z in v["z_mean"]]
        rms = [z for v in s["values"].values() for z in v["z_rms"]]
        out.append(
            f"`{proto}`: the largest |mean error| is {max(zs):.1f} of its standard errors over {s['keys']} keys "
            f"(unbiased: within about 2); the RMS of error / reported error is {min(rms):.2f} to {max(rms):.2f} "
            "(calibrated error bars: about 1)."
        )
    return "Conclusion: " + " ".join(out)


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
