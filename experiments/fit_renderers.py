"""Do the fit's renders and the target's agree in the fit's own metric?  Fit renderer vs target renderer.

    python experiments/fit_renderers.py --kind grey --rounds 64

A fit is unbiased only if its renders (the fit's estimator, equiangular by
default, with the frozen free-flight proposal of ``FitConfig.proposal``) have
the same mean as the target's (free flight).  This renders both at the
truth, interleaved, ``--rounds`` times with fresh keys: each round one call of
the fit's residual program (:func:`jaxvpt.fitting.problem.fog_images`, its two
renders at ``--spp`` each) and one free-flight render of as many paths.  It
compares their weighted image sums with the fit's per-pixel weights, and the
parameter shift their difference would cause: the Gauss-Newton step
``-(J^T W J)^-1 J^T W (I_fit - I_target)`` with the fit's Jacobian at the truth.
Writes ``--out/fit_renderers_KIND_SIZE.{json,md}``.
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
from fit_bias import KINDS, plain, truth_of  # noqa: E402
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402
from jaxvpt.fitting import FitConfig  # noqa: E402
from jaxvpt.fitting.problem import fog_images  # noqa: E402


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kind", choices=sorted(KINDS), default="grey")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--max-depth", type=int, default=24)
    p.add_argument("--spp", type=int, default=2048, help="paths per pixel of each of the fit program's two renders")
    p.add_argument("--rounds", type=int, default=32)
    p.add_argument("--out", type=Path, default=HERE / "results")
    return p.parse_args(argv)


def main(argv=None):
    a = parse(argv)
    scene_name, params = KINDS[a.kind]
    scene = jaxvpt.load_scene(scene_name, width=a.size, height=a.size, max_depth=a.max_depth)
    truth = truth_of(a.kind, scene)
    gain = float(truth.get("exposure", 1.0))
    ref = gain * np.asarray(jaxvpt.render(scene, key=jax.random.key(7), spp=4 * a.spp, estimator="freeflight"))
    s = jaxvpt.fit_setup(
        scene, ref, params=params, init={q: plain(v) for q, v in truth.items()}, config=FitConfig(max_depth=a.max_depth)
    )
    problem = s.args[1]
    problem = eqx.tree_at(lambda p: p.scene, problem, problem.scene.replace(spp=a.spp))
    v = s.coordinates.values(jnp.asarray(s.y0))
    w2 = np.asarray(problem.weight, np.float64) ** 2
    fit_render = jax.jit(lambda key: fog_images(v, problem, key).mean(0))
    jac = jax.jit(
        lambda key: jax.jacfwd(lambda th: fog_images(s.coordinates.values(th), problem, key).mean(0))(jnp.asarray(s.y0))
    )
    J = np.moveaxis(np.asarray(jac(jax.random.key(3)), np.float64), -1, 0)  # (p, h, w, 3), in theta
    A = np.einsum("ihwc,jhwc,hwc->ij", J, J, w2)
    T = np.asarray(jax.jacfwd(s.coordinates.physical)(jnp.asarray(s.y0)), np.float64)  # d value / d theta
    labels = list(s.coordinates.labels())
    scale = np.where([lab == "g" for lab in labels], 1.0, np.abs(np.asarray(s.coordinates.physical(s.y0))))
    sums, shifts, t0 = {"fit": [], "target": []}, [], time.perf_counter()
    for i in range(a.rounds):
        img_fit = np.asarray(fit_render(jax.random.key(10_000 + i)), np.float64)
        img_tgt = gain * np.asarray(
            jaxvpt.render(scene, key=jax.random.key(20_000 + i), spp=2 * a.spp, estimator="freeflight"), np.float64
        )
        w = np.asarray(problem.weight, np.float64)
        sums["fit"].append(float((w * img_fit).sum()))
        sums["target"].append(float((w * img_tgt).sum()))
        step = -np.linalg.solve(A, np.einsum("ihwc,hwc->i", J, w2 * (img_fit - img_tgt)))
        shifts.append((T @ step) / scale)  # relative (g: absolute) shift of each value
        if (i + 1) % 8 == 0 or i + 1 == a.rounds:
            print(f"{i + 1} rounds, {time.perf_counter() - t0:.0f} s: " + report_line(sums, shifts, labels), flush=True)
    out = summary(sums, shifts, labels)
    doc = dict(
        kind=a.kind,
        config={k: str(x) for k, x in vars(a).items()},
        estimator=s.scene.estimator,
        summary=out,
        commit=head_commit(),
        command="python experiments/fit_renderers.py " + " ".join(sys.argv[1:] if argv is None else argv),
    )
    a.out.mkdir(parents=True, exist_ok=True)
    name = f"fit_renderers_{a.kind}_{a.size}" + ("" if a.max_depth == 24 else f"_d{a.max_depth}")
    (a.out / f"{name}.json").write_text(json.dumps(doc, indent=2) + "\n")
    (a.out / f"{name}.md").write_text(markdown(a, doc))


def summary(sums, shifts, labels) -> dict:
    f, t = np.array(sums["fit"]), np.array(sums["target"])
    n = len(f)
    ratio = f.mean() / t.mean() - 1.0
    se = np.sqrt(f.var(ddof=1) / f.mean() ** 2 + t.var(ddof=1) / t.mean() ** 2) / np.sqrt(n) if n > 1 else np.inf
    sh = np.array(shifts)
    se_sh = sh.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.full(sh.shape[1], np.inf)
    return dict(
        rounds=n,
        weighted_sum_diff=float(ratio),
        weighted_sum_se=float(se),
        shift={lab: dict(mean=float(m), se=float(e)) for lab, m, e in zip(labels, sh.mean(0), se_sh)},
    )


def report_line(sums, shifts, labels) -> str:
    s = summary(sums, shifts, labels)
    return (
        f"weighted sum fit/target - 1 = {s['weighted_sum_diff']:+.4%} +- {s['weighted_sum_se']:.4%}; shift "
        + ", ".join(f"{k} {v['mean']:+.4%} +- {v['se']:.4%}" for k, v in s["shift"].items())
    )


def markdown(a, doc) -> str:
    s = doc["summary"]
    z = s["weighted_sum_diff"] / s["weighted_sum_se"]
    lines = [
        f"# Do the fit's renders and the target's agree? ({a.kind})",
        "",
        f"{KINDS[a.kind][0]} at {a.size}x{a.size}, max_depth {a.max_depth}, at the truth: the fit's residual program "
        f"({doc['estimator']} with the fit's free-flight proposal) against free flight, {s['rounds']} interleaved "
        f"rounds of {2 * a.spp} paths per pixel each.",
        "",
        f"Command: `{doc['command']}` (commit {doc['commit']}).",
        "",
        "| measure | fit / target - 1 | its standard error |",
        "|---|---|---|",
        f"| weighted image sum (the fit's weights) | {s['weighted_sum_diff']:+.4%} | {s['weighted_sum_se']:.4%} |",
    ]
    for k, v in s["shift"].items():
        lines.append(f"| shift of {k} the difference would cause | {v['mean']:+.4%} | {v['se']:.4%} |")
    lines += [
        "",
        f"Conclusion: the weighted sums differ by {z:+.1f} standard errors (agreeing renderers: within about 2).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    jaxvpt.enable_compilation_cache()
    main()
