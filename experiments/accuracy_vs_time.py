"""What accuracy costs in time: error vs wall time for every estimator, spp and max_depth.

    python experiments/accuracy_vs_time.py                  # the committed study (32x32, ~30 min on 2 cores)
    python experiments/accuracy_vs_time.py --size 16 --spp-max 64 --depths 1,4 --scenes thin   # quick look

For each scene (cornell_fog, thin, dense, white):

1. A converged reference: ``--ref-spp`` paths per pixel at ``--ref-depth`` with
   ``freeflight+equiangular`` and Russian roulette after 8 vertices (unbiased
   for that depth), saved as EXR (mean and standard error) under
   ``--out/reference/`` and reused if present.
2. The depth-truncation bias of every max_depth up to ``--ref-depth``, from
   one set of deep paths (``jaxvpt.render_depths``: the truncated and
   the full estimate share their paths, so their difference has little noise).
3. For every estimator x max_depth: 8 renders at 1 spp and ``spp-max / 16``
   renders at 16 spp, each with a fresh key.  The error at N spp is measured
   on disjoint groups of those renders (N = 1, 2, 4, 8 from the 1-spp ones;
   N = 16 .. spp-max from the 16-spp ones), averaged over the groups, and
   corrected for the reference's own variance.  The time at N spp is N (or
   N / 16) times the median time of one render; compilation is timed
   separately (ahead-of-time ``lower().compile()``) and excluded.

The error is the relative RMSE: sqrt(mean over pixels and channels of
(estimate - reference)^2) / mean(reference), over the pixels that do not
see the light directly (``rel_rmse``).  The light's own edge pixels are
excluded because their variance comes from the pixel filter (a sample sees
the light or the ceiling), is the same for every estimator, and was measured
at 81-85% of the whole image's variance at 32x32; ``rel_rmse_all`` keeps
them.  Efficiency is 1 / (MSE x time).
Outputs (under ``--out``): ``accuracy_vs_time.json`` (every measurement),
``accuracy_vs_time.md`` (tables), ``accuracy_vs_time.png`` (error vs time per
scene, one curve per estimator: its Pareto front over spp and max_depth; the
overall Pareto front in black) and ``depth_bias.png``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import jaxvpt  # noqa: E402
from jaxvpt import io, render_depths, render_progressive  # noqa: E402
from jaxvpt.rendering.images import lower_render  # noqa: E402
from jaxvpt.scene.settings import ESTIMATORS  # noqa: E402

sys.path.insert(0, str(HERE))
from provenance import head_commit, stored_commit  # noqa: E402

SCENES = ("cornell_fog", "thin", "dense", "white")
BLOCK = 16  # spp per render for N >= 16
SMALL = (1, 2, 4, 8)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=32, help="image width = height (default 32)")
    p.add_argument("--spp-max", type=int, default=1024, help="largest spp (a power of 2 >= 16)")
    p.add_argument("--depths", default="1,2,4,8,16,32,64", help="max_depth values")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--estimators", default=",".join(ESTIMATORS))
    p.add_argument("--ref-spp", type=int, default=8192)
    p.add_argument("--ref-depth", type=int, default=64)
    p.add_argument("--bias-spp", type=int, default=256, help="spp of the depth-truncation-bias run")
    p.add_argument("--repeats-small", type=int, default=8, help="1-spp renders per configuration")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--report-only", action="store_true", help="redraw tables and plots from --out's JSON")
    a = p.parse_args(argv)
    a.depths = [int(x) for x in a.depths.split(",")]
    a.scenes = a.scenes.split(",")
    a.estimators = a.estimators.split(",")
    bad = [e for e in a.estimators if e not in ESTIMATORS]
    if bad:
        p.error(f"unknown estimator(s) {bad}; expected some of {ESTIMATORS}")
    if a.spp_max < BLOCK or a.spp_max & (a.spp_max - 1):
        p.error("--spp-max must be a power of 2 >= 16")
    if max(a.depths) > a.ref_depth:
        p.error("--depths must not exceed --ref-depth")
    return a


def load(name, size, **kw):
    return jaxvpt.load_scene(ROOT / "scenes" / f"{name}.toml", width=size, height=size, **kw)


def reference(name, args):
    """Mean and standard error of the converged image (cached as EXR)."""
    d = args.out / "reference"
    stem = f"{name}_{args.size}x{args.size}_d{args.ref_depth}_spp{args.ref_spp}"
    pm, ps = d / f"{stem}.exr", d / f"{stem}_stderr.exr"
    if pm.exists() and ps.exists():
        return io.read_exr(pm).astype(np.float64), io.read_exr(ps).astype(np.float64), None
    scene = load(
        name, args.size, spp=args.ref_spp, max_depth=args.ref_depth, estimator="freeflight+equiangular", rr_depth=8
    )
    t = time.perf_counter()
    r = render_progressive(scene, key=jax.random.key(12345), progress=not args.no_progress)
    wall = time.perf_counter() - t
    d.mkdir(parents=True, exist_ok=True)
    io.write_exr(pm, np.asarray(r.mean))
    io.write_exr(ps, np.asarray(r.stderr))
    return np.asarray(r.mean, np.float64), np.asarray(r.stderr, np.float64), wall


def light_mask(name, args):
    """True where a pixel never sees an emitter directly (max_depth 0 image is black)."""
    scene = load(name, args.size, spp=256, max_depth=0, chunk=min(1 << 14, args.size * args.size * 256))
    direct = np.asarray(jaxvpt.render(scene, key=jax.random.key(5)))
    return np.all(direct == 0, axis=-1, keepdims=True) & np.ones(direct.shape, bool)


def depth_bias(name, args, ref_mean, mask):
    """Relative RMS truncation bias of max_depth 1 .. ref_depth, and its standard error."""
    scene = load(
        name,
        args.size,
        spp=args.bias_spp,
        max_depth=args.ref_depth,
        estimator="freeflight+equiangular",
        chunk=min(1 << 14, args.size * args.size * args.bias_spp),
    )
    _, bias, se = render_depths(scene, key=jax.random.key(777))
    b, s = np.asarray(bias, np.float64)[:, mask], np.asarray(se, np.float64)[:, mask]
    scale = ref_mean[mask].mean()
    ms = np.maximum((b * b - s * s).reshape(len(b), -1).mean(1), 0.0)  # unbiased squared bias
    return np.sqrt(ms) / scale, np.sqrt((s * s).reshape(len(s), -1).mean(1)) / scale


def compile_for(scene):
    t = time.perf_counter()
    c = lower_render(scene, jax.random.key(0)).compile()
    return c, time.perf_counter() - t


def timed(fn, scene, key):
    t = time.perf_counter()
    r = fn(scene, key)
    m = np.asarray(r.mean, np.float64)  # waits for the result
    return m, time.perf_counter() - t


def measure(scene_small, scene_block, fns, ref_mean, ref_se, mask, args, seed):
    """Relative RMSE and seconds for N in SMALL and 16 .. spp_max."""
    f1, fb = fns
    key = jax.random.key(seed)
    small = [timed(f1, scene_small, jax.random.fold_in(key, i)) for i in range(args.repeats_small)]
    blocks = [timed(fb, scene_block, jax.random.fold_in(key, 10_000 + i)) for i in range(args.spp_max // BLOCK)]
    t1 = statistics.median(t for _, t in small)
    tb = statistics.median(t for _, t in blocks)
    rows = []

    def err(images, n_per, sel=mask):
        groups = len(images) // n_per
        mse = [
            np.mean(((np.mean(images[g * n_per : (g + 1) * n_per], axis=0) - ref_mean)[sel]) ** 2)
            for g in range(groups)
        ]
        ref_var = np.mean(ref_se[sel] ** 2)
        return float(np.sqrt(max(np.mean(mse) - ref_var, 0.0)) / ref_mean[sel].mean()), groups

    everything = np.ones(mask.shape, bool)

    imgs1 = [m for m, _ in small]
    for n in SMALL:
        if n <= len(imgs1):
            e, g = err(imgs1, n)
            rows.append(dict(spp=n, rel_rmse=e, rel_rmse_all=err(imgs1, n, everything)[0], seconds=n * t1, groups=g))
    imgsb = [m for m, _ in blocks]
    n = 1
    while n * BLOCK <= args.spp_max:
        e, g = err(imgsb, n)
        rows.append(
            dict(spp=n * BLOCK, rel_rmse=e, rel_rmse_all=err(imgsb, n, everything)[0], seconds=n * tb, groups=g)
        )
        n *= 2
    # pooled per-path variance (relative): 16 x the per-pixel variance of the 16-spp block means,
    # averaged over the pixels; uses every path, so it is the steadiest efficiency figure
    var_blocks = np.var(np.stack(imgsb), axis=0, ddof=1)[mask]
    rel_var = float(BLOCK * var_blocks.mean() / ref_mean[mask].mean() ** 2)
    return rows, t1, tb, rel_var


def pareto(points):
    """Indices of the (time, error) points no other point beats in both."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], np.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def run(args):
    args.out.mkdir(parents=True, exist_ok=True)
    hw = args.size * args.size
    results = dict(
        config=dict(
            size=args.size,
            spp_max=args.spp_max,
            depths=args.depths,
            ref_spp=args.ref_spp,
            ref_depth=args.ref_depth,
            bias_spp=args.bias_spp,
            estimators=args.estimators,
        ),
        machine=dict(
            platform=platform.platform(),
            processor=platform.processor(),
            jax=jax.__version__,
            device=str(jax.devices()[0]),
        ),
        scenes={},
        compile_s={},
        commit=head_commit(),
    )
    compiled = {}
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    total = len(args.scenes) * len(args.estimators) * len(args.depths)
    bar = tqdm(total=total, desc="configs", disable=args.no_progress or tqdm is None) if tqdm else None
    for name in args.scenes:
        ref_mean, ref_se, ref_wall = reference(name, args)
        mask = light_mask(name, args)
        bias, bias_se = depth_bias(name, args, ref_mean, mask)
        entry = dict(
            reference_rel_stderr=float(np.sqrt(np.mean(ref_se[mask] ** 2)) / ref_mean[mask].mean()),
            reference_wall_s=ref_wall,
            pixels_excluded=int((~mask[..., 0]).sum()),
            depth_bias={str(d): float(bias[d - 1]) for d in range(1, args.ref_depth + 1)},
            depth_bias_stderr={str(d): float(bias_se[d - 1]) for d in range(1, args.ref_depth + 1)},
            runs=[],
            variance=[],
        )
        for est in args.estimators:
            for depth in args.depths:
                s1 = load(name, args.size, spp=1, max_depth=depth, estimator=est, chunk=hw)
                sb = load(name, args.size, spp=BLOCK, max_depth=depth, estimator=est, chunk=min(1 << 14, hw * BLOCK))
                k = (est, depth)
                if k not in compiled:  # the four scenes share one structure: compile once
                    (c1, t1), (cb, tb) = compile_for(s1), compile_for(sb)
                    compiled[k] = (c1, cb)
                    results["compile_s"][f"{est}/d{depth}"] = dict(spp1=t1, spp16=tb)
                seed = (SCENES.index(name) if name in SCENES else 9) * 1000 + ESTIMATORS.index(est) * 100 + depth
                rows, t1, tb, rel_var = measure(s1, sb, compiled[k], ref_mean, ref_se, mask, args, seed=seed)
                entry["variance"].append(
                    dict(
                        estimator=est,
                        max_depth=depth,
                        rel_var_per_path=rel_var,
                        seconds_per_spp=tb / BLOCK,
                        rel_bias=float(bias[depth - 1]),
                    )
                )
                for r in rows:
                    r.update(estimator=est, max_depth=depth, rel_bias=float(bias[depth - 1]))
                entry["runs"].extend(rows)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"{name} {est} d{depth}: {tb:.3f} s / 16 spp")
        results["scenes"][name] = entry
        io.write_json(args.out / "accuracy_vs_time.json", results)  # nothing lost if interrupted later
    if bar is not None:
        bar.close()
    return results


def efficiency_table(results, depth):
    """Markdown: per scene, 1 / (relative variance per path x seconds per spp) relative to freeflight.

    The variance is pooled over every path of the configuration (see measure);
    this is the efficiency of the variance part, the same at every spp.
    """
    ests = results["config"]["estimators"]
    lines = ["| scene | " + " | ".join(ests) + " |", "|---|" + "---|" * len(ests)]
    for name, entry in results["scenes"].items():
        eff = {}
        for v in entry["variance"]:
            if v["max_depth"] == depth:
                eff[v["estimator"]] = 1.0 / (v["rel_var_per_path"] * v["seconds_per_spp"])
        base = eff.get("freeflight", float("nan"))
        lines.append(f"| {name} | " + " | ".join(f"{eff.get(e, float('nan')) / base:.2f}" for e in ests) + " |")
    return "\n".join(lines)


def equal_time_table(results, budget):
    """Markdown: best relative RMSE each estimator reaches within ``budget`` seconds (any spp and
    max_depth: the Pareto front), and the MSE ratio freeflight / estimator (efficiency at equal time)."""
    ests = results["config"]["estimators"]
    lines = ["| scene | " + " | ".join(ests) + " |", "|---|" + "---|" * len(ests)]
    for name, entry in results["scenes"].items():
        best = {}
        for e in ests:
            errs = [
                r["rel_rmse"]
                for r in entry["runs"]
                if r["estimator"] == e and 0 < r["rel_rmse"] and r["seconds"] <= budget
            ]
            best[e] = min(errs) if errs else float("nan")
        base = best.get("freeflight", float("nan"))
        lines.append(f"| {name} | " + " | ".join(f"{best[e]:.3f} ({(base / best[e]) ** 2:.1f}x)" for e in ests) + " |")
    return "\n".join(lines)


def error_table(results, spp=64, depth=8):
    ests = results["config"]["estimators"]
    lines = ["| scene | " + " | ".join(f"{e}: rel. RMSE / time" for e in ests) + " |", "|---|" + "---|" * len(ests)]
    for name, entry in results["scenes"].items():
        cells = []
        for e in ests:
            r = [x for x in entry["runs"] if x["estimator"] == e and x["spp"] == spp and x["max_depth"] == depth]
            cells.append(f"{r[0]['rel_rmse']:.4f} / {r[0]['seconds']:.3f} s" if r else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bias_table(results, depths):
    lines = ["| scene | " + " | ".join(f"D={d}" for d in depths) + " |", "|---|" + "---|" * len(depths)]
    for name, entry in results["scenes"].items():
        lines.append(f"| {name} | " + " | ".join(f"{entry['depth_bias'][str(d)]:.2%}" for d in depths) + " |")
    return "\n".join(lines)


def conclusion(results, budget: float = 1.0) -> str:
    """Per scene, the estimator with the lowest error within ``budget`` seconds and its
    equal-time MSE ratio to free flight."""
    parts, winners = [], set()
    for name, entry in results["scenes"].items():
        best = {}
        for e in results["config"]["estimators"]:
            errs = [
                r["rel_rmse"]
                for r in entry["runs"]
                if r["estimator"] == e and 0 < r["rel_rmse"] and r["seconds"] <= budget
            ]
            if errs:
                best[e] = min(errs)
        if best:
            e = min(best, key=best.get)
            winners.add(e)
            vs = (
                f", {(best['freeflight'] / best[e]) ** 2:.1f}x free flight's efficiency" if "freeflight" in best else ""
            )
            parts.append(f"{name}: `{e}` ({best[e]:.3f}{vs})")
    verdict = (
        f"`{winners.pop()}` wins every scene."
        if len(winners) == 1
        else "No estimator wins every scene: which one to use depends on the fog (tables below)."
    )
    return (
        f"Conclusion: the lowest relative RMSE within {budget} s of rendering, per scene: "
        + "; ".join(parts)
        + ". "
        + verdict
    )


def write_report(results, out: Path):
    cfg = results["config"]
    md = [
        "# What does accuracy cost in time, per estimator, spp and max_depth?",
        "",
        f"Error against render time at {cfg['size']}x{cfg['size']}; reference {cfg['ref_spp']} spp at max_depth "
        f"{cfg['ref_depth']}.",
        "",
        f"Command: `python experiments/accuracy_vs_time.py` (`--report-only` rewrites this file from the JSON); "
        f"commit {stored_commit(results, out / 'accuracy_vs_time.json')}; {results['machine']['platform']}, "
        f"{results['machine']['device']}, jax {results['machine']['jax']}.",
        "",
        conclusion(results),
        "",
        "![error vs time](accuracy_vs_time.png)",
        "",
        "## Equal time: best relative RMSE within the budget (MSE ratio freeflight / estimator)",
        "",
        "Over every spp and max_depth measured (the estimator's Pareto front); bias from depth truncation included.",
        "",
    ]
    for budget in (0.1, 1.0):
        md += [f"Budget {budget} s:", "", equal_time_table(results, budget), ""]
    md += [
        "## Efficiency 1 / (variance x time) relative to freeflight, same max_depth",
        "",
        "Variance per path pooled over all paths of a configuration (pixels that see the light directly "
        "excluded). Rare very bright paths make this figure unsteady: compare depth 8 with 64.",
        "",
    ]
    for d in sorted({8, max(cfg["depths"])} & set(cfg["depths"])):
        md += [f"max_depth {d}:", "", efficiency_table(results, d), ""]
    md += [
        "## Relative RMSE and time at 64 spp, max_depth 8",
        "",
        error_table(results, 64, 8),
        "",
        "## Relative RMS depth-truncation bias (vs the reference depth)",
        "",
        bias_table(results, [d for d in cfg["depths"]]),
        "",
    ]
    comp = results["compile_s"]
    if comp:
        md += [
            "## Compile time (s, 16-spp program)",
            "",
            "| estimator | " + " | ".join(f"D={d}" for d in cfg["depths"]) + " |",
            "|---|" + "---|" * len(cfg["depths"]),
        ]
        for e in cfg["estimators"]:
            md.append(
                f"| {e} | "
                + " | ".join(f"{comp.get(f'{e}/d{d}', {}).get('spp16', float('nan')):.1f}" for d in cfg["depths"])
                + " |"
            )
    text = "\n".join(md) + "\n"
    with io.atomic_path(out / "accuracy_vs_time.md") as p:
        Path(p).write_text(text)
    return text


def plot(results, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["scenes"])
    ests = results["config"]["estimators"]
    colors = dict(zip(ESTIMATORS, ["tab:gray", "tab:blue", "tab:orange", "tab:green", "tab:red"]))
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names):
        runs = [r for r in results["scenes"][name]["runs"] if r["rel_rmse"] > 0]
        for e in ests:
            rs = [r for r in runs if r["estimator"] == e]
            pts = [(r["seconds"], r["rel_rmse"]) for r in rs]
            ax.scatter(*zip(*pts), s=6, alpha=0.25, color=colors[e]) if pts else None
            f = pareto(pts)
            if f:
                ax.plot([pts[i][0] for i in f], [pts[i][1] for i in f], "-o", ms=3, color=colors[e], label=e)
        allp = [(r["seconds"], r["rel_rmse"]) for r in runs]
        f = pareto(allp)
        ax.step([allp[i][0] for i in f], [allp[i][1] for i in f], "k--", where="post", lw=1, label="Pareto front")
        ax.set(xscale="log", yscale="log", xlabel="wall time (s, compile excluded)", ylabel="relative RMSE", title=name)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    with io.atomic_path(out / "accuracy_vs_time.png") as p:
        fig.savefig(p, dpi=110, format="png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name in names:
        e = results["scenes"][name]
        d = np.array([int(k) for k in e["depth_bias"]])
        b = np.array(list(e["depth_bias"].values()))
        keep = (b > 0) & (d < d.max())
        ax.plot(d[keep], b[keep], "-o", ms=3, label=name)
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="max_depth",
        ylabel="relative RMS truncation bias",
        title="depth-truncation bias",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with io.atomic_path(out / "depth_bias.png") as p:
        fig.savefig(p, dpi=110, format="png")
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    if args.report_only:
        results = json.loads((args.out / "accuracy_vs_time.json").read_text())
    else:
        t = time.perf_counter()
        results = run(args)
        results["wall_s"] = time.perf_counter() - t
        io.write_json(args.out / "accuracy_vs_time.json", results)
    print(write_report(results, args.out))
    plot(results, args.out)
    print(f"wrote {args.out}/accuracy_vs_time.{{json,md,png}} and depth_bias.png in {results['wall_s']:.0f} s")


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
