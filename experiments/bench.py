"""Benchmark: forward paths/s per estimator, roulette, gradients and a fit to 1%.

    python experiments/bench.py                 # 128x128, 64 spp, max_depth 8 (gradient rows 64x64, 16 spp)
    python experiments/bench.py --spp 16 --size 64 --repeats 2 --skip-fit   # quicker

Each configuration runs in its own process (so peak memory is its own) and
is timed as the median of ``--repeats`` renders after compilation.  Prints a
markdown table and writes it with a plot to ``experiments/results/``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIGS = [("cornell_fog", "freeflight"), ("cornell_fog", "seed"), ("cornell_fog", "transmittance-branch"),
           ("cornell_fog", "equiangular"), ("cornell_fog", "freeflight+equiangular"),
           ("nofog", "freeflight"), ("nofog", "seed")]
# deep paths (max_depth 64): Russian roulette and path thinning, (rr_depth, thin_depth)
RR_CONFIGS = [("cornell_fog", "freeflight", 0, 0), ("cornell_fog", "freeflight", 4, 0),
              ("cornell_fog", "freeflight", 0, 8), ("cornell_fog", "freeflight", 4, 8)]


def run_one(scene_name, estimator, size, spp, depth, repeats, chunk, rr_depth=0, thin_depth=0):
    import jax

    import jaxvpt
    from jaxvpt.render import _render_stats

    kw = dict(width=size, height=size, spp=spp, max_depth=depth, estimator=estimator, rr_depth=rr_depth,
              thin_depth=thin_depth)
    if chunk:
        kw["chunk"] = chunk
    scene = jaxvpt.load_scene(ROOT / "scenes" / f"{scene_name}.toml", **kw)
    key = jax.random.key(0)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    compiled = _render_stats.lower(scene, key).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(scene, jax.random.key(i + 1)).mean)
        times.append(time.perf_counter() - t)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    dt = statistics.median(times)
    paths = size * size * spp
    return dict(
        scene=scene_name, estimator=estimator, size=size, spp=spp, max_depth=depth, chunk=scene.chunk, rr_depth=rr_depth,
        thin_depth=thin_depth,
        compile_s=compile_s, render_s=dt, mpaths_s=paths / dt / 1e6, ms_per_spp=dt / spp * 1e3,
        peak_rss_mb=rss1 / 1024, rss_growth_mb=(rss1 - rss0) / 1024, device=str(jax.devices()[0]),
    )


def run_gradients(size, spp, depth, repeats, checkpoint):
    """Forward render, forward-mode Jacobian (2 params) and reverse-mode gradient, same settings.

    Peak RSS is this process's (it runs alone): compile plus the largest run.
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxvpt

    scene = jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml", width=size, height=size, spp=spp, max_depth=depth,
                              checkpoint=checkpoint)

    def img(p, k):
        s = eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t), scene, (p[0], p[1]))
        return jaxvpt.render(s, key=k)

    p0 = jnp.array([float(scene.medium.sigma_s), float(scene.medium.sigma_t)], jnp.float32)
    fns = dict(render=jax.jit(img), jacfwd=jax.jit(jax.jacfwd(img)),
               grad=jax.jit(jax.grad(lambda p, k: img(p, k).sum())))
    out = dict(size=size, spp=spp, max_depth=depth, checkpoint=checkpoint)
    for name, f in fns.items():
        if checkpoint and name != "grad":
            continue
        compiled = f.lower(p0, jax.random.key(0)).compile()
        mem = compiled.memory_analysis()
        out[f"{name}_temp_mb"] = (mem.temp_size_in_bytes / 2**20) if mem is not None else None
        jax.block_until_ready(compiled(p0, jax.random.key(0)))
        times = []
        for i in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(compiled(p0, jax.random.key(i + 1)))
            times.append(time.perf_counter() - t)
        out[f"{name}_s"] = statistics.median(times)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def run_fit_to_1pct(size, spp, solver, max_steps=64, keys=(7,), estimator=None):
    """Wall time until both estimates are within 1% of the truth (and whether they stay
    there), from a start 5x too dense, one fit per key; a first fit compiles, the timed
    ones reuse it."""
    import jax

    import jaxvpt

    scene = jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml", width=size, height=size)
    truth = (float(scene.medium.sigma_s), float(scene.medium.sigma_t))
    target = fit_target(scene, size)
    t0 = time.perf_counter()
    # warm-up from the truth: compiles the presearch and every program of the solver (gn: past burn-in)
    spp = spp or None  # 0: the fit's own default
    jaxvpt.fit(scene, target, spp=spp, key=jax.random.key(99), max_steps=12 if solver == "gn" else 2, solver=solver,
               estimator=estimator)
    compile_s = time.perf_counter() - t0  # (the warm-up's iterations included)
    rows = []
    for k in keys:
        r = jaxvpt.fit(scene, target, init=dict(sigma_s=5 * truth[0], sigma_t=5 * truth[1]), spp=spp, solver=solver,
                       key=jax.random.key(k), max_steps=max_steps, tol=0.0, estimator=estimator)
        ok = [abs(v["sigma_s"] / truth[0] - 1) < 0.01 and abs(v["sigma_t"] / truth[1] - 1) < 0.01
              for v in r.estimate_history]
        # first iteration from which every later estimate stays within 1%
        settle = next((i for i in range(len(ok)) if all(ok[i:])), None)
        first = ok.index(True) if True in ok else None
        t = [x - r.compile_s for x in r.time_history]
        rows.append(dict(size=size, spp=spp or 0, fit_spp=r.spp, solver=solver, key=k, estimator=r.estimator, max_depth=r.max_depth, wall_s=r.wall_s,
                         compile_s=compile_s, iterations=r.iterations, renders=r.renders, pairs=r.pairs, err_s=r.values["sigma_s"] / truth[0] - 1,
                         err_t=r.values["sigma_t"] / truth[1] - 1, per_iteration_s=r.wall_s / max(r.iterations, 1),
                         mc_stderr_s=(r.mc_stderr or {}).get("sigma_s", float("nan")) / truth[0],
                         mc_stderr_t=(r.mc_stderr or {}).get("sigma_t", float("nan")) / truth[1],
                         first_1pct_s=None if first is None else t[first],
                         settled_1pct_s=None if settle is None else t[settle], settled=settle is not None))
    return rows


FIT_TARGET_SPP, FIT_TARGET_DEPTH = 4096, 64


def fit_target(scene, size):
    """The deep, high-spp target of the fit rows, cached as EXR (the same cache as fit_fog.py)."""
    import jax

    import jaxvpt
    from jaxvpt import io

    path = HERE / "results" / "fit_targets" / f"cornell_fog_{size}x{size}_spp{FIT_TARGET_SPP}_d{FIT_TARGET_DEPTH}.exr"
    if path.exists():
        return io.read_exr(path)[..., :3]
    img = jaxvpt.render(scene, key=jax.random.key(2024), spp=FIT_TARGET_SPP, max_depth=FIT_TARGET_DEPTH,
                        estimator="freeflight+equiangular")
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_exr(path, img)
    return io.read_exr(path)[..., :3]


def fit_rows(a, sub):
    """Time-to-1% fit rows (each fit in its own process); also written to bench_fit.{md,json}."""
    lines = [f"Fit of cornell_fog at 64x64 from a start 5x too dense (both coefficients), "
             f"target {FIT_TARGET_SPP} spp at max_depth {FIT_TARGET_DEPTH} (cached EXR), {a.fit_steps} iterations, "
             "one fit per key; times exclude compilation (a first fit compiles):", "",
             "| solver | spp | key | sigma_s error | sigma_t error | iterations | s / iteration | wall s | compile s | "
             "first within 1% | settled within 1% from |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = []
    runs = [("gn", spp, a.fit_keys) for spp in a.fit_spp] + [("lm", 16, 1)]
    for solver, spp, n_keys in runs:
        keys = [str(7 + i) for i in range(n_keys)]
        for f in sub("--fit", solver, "--size", "64", "--spp", str(spp), "--fit-steps", str(a.fit_steps),
                     "--fit-key", *keys, *(["--fit-estimator", a.fit_estimator] if a.fit_estimator else [])):
            rows.append(f)
            first = f"{f['first_1pct_s']:.1f} s" if f["first_1pct_s"] is not None else "never"
            settled = f"{f['settled_1pct_s']:.1f} s" if f["settled"] else "never"
            label = f"{f['fit_spp']} (default)" if not spp else str(spp)
            lines.append(f"| {solver} | {label} | {f['key']} | {f['err_s']:+.2%} | {f['err_t']:+.2%} | {f['iterations']} | "
                         f"{f['per_iteration_s']:.2f} | {f['wall_s']:.1f} | {f['compile_s']:.1f} | {first} | {settled} |")
    med = lambda xs: statistics.median(xs) if xs else None  # noqa: E731
    lines.append("")
    for spp in a.fit_spp:
        gn = [f for f in rows if f["solver"] == "gn" and f["spp"] == spp]
        firsts = [f["first_1pct_s"] if f["first_1pct_s"] is not None else math.inf for f in gn]
        settles = [f["settled_1pct_s"] if f["settled"] else math.inf for f in gn]
        sec = lambda x: "never" if not math.isfinite(x) else f"{x:.1f} s"  # noqa: E731
        label = f"its default spp ({gn[0]['fit_spp']})" if not spp and gn else f"{spp} spp"
        lines += [f"gn at {label} over {len(gn)} keys: median first within 1% {sec(med(firsts))}, median settled "
                  f"from {sec(med(settles))}, {sum(f['settled'] for f in gn)} of {len(gn)} settled; RMS final error "
                  f"sigma_s {math.sqrt(statistics.mean(f['err_s'] ** 2 for f in gn)):.2%}, "
                  f"sigma_t {math.sqrt(statistics.mean(f['err_t'] ** 2 for f in gn)):.2%}.", ""]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_fit.md").write_text("\n".join(lines) + "\n")
    (out / "bench_fit.json").write_text(json.dumps(rows, indent=2) + "\n")
    return lines, rows


def run_progressive(scene_name, estimator, size, spp, depth, all_cores):
    """``render_progressive`` (the CLI's path) on one CPU device, or with every
    core exposed as a device (``all_cores``; chunk groups round-robin)."""
    if all_cores:
        from jaxvpt.cli import use_all_cpu_cores

        use_all_cpu_cores()
    import jax

    import jaxvpt

    scene = jaxvpt.load_scene(ROOT / "scenes" / f"{scene_name}.toml", width=size, height=size, spp=spp,
                              max_depth=depth, estimator=estimator)
    jaxvpt.render_progressive(scene, key=jax.random.key(0), progress=False)  # the first call compiles
    r = jaxvpt.render_progressive(scene, key=jax.random.key(1), progress=False)
    return dict(scene=scene_name, estimator=estimator, devices=len(jax.local_devices()),
                compile_s=r.compile_s, render_s=r.render_s, mpaths_s=size * size * spp / r.render_s / 1e6)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=0, help="paths per chunk (0: the scene default)")
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--one", nargs=2, metavar=("SCENE", "ESTIMATOR"), help=argparse.SUPPRESS)
    ap.add_argument("--progressive", type=int, default=-1, help=argparse.SUPPRESS)  # 0: one device, 1: all cores
    ap.add_argument("--rr", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--thin", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--grad", type=int, default=-1, help=argparse.SUPPRESS)
    ap.add_argument("--fit", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--grad-size", type=int, default=64, help="image size of the gradient rows (default 64)")
    ap.add_argument("--grad-spp", type=int, default=16, help="spp of the gradient rows (default 16)")
    ap.add_argument("--skip-fit", action="store_true", help="skip the time-to-1%% fit rows")
    ap.add_argument("--fit-only", action="store_true", help="only the fit rows (bench_fit.{md,json})")
    ap.add_argument("--fit-steps", type=int, default=96, help="iterations of each timed fit (default 96)")
    ap.add_argument("--fit-keys", type=int, default=4, help="gn fits (keys) per spp in the fit rows (default 4)")
    ap.add_argument("--fit-spp", type=lambda v: [int(x) for x in v.split(",")], default=[0, 16],
                    help="spp per render of the gn fit rows, comma-separated, 0: the fit's default (default 0,16)")
    ap.add_argument("--fit-key", type=int, nargs="+", default=[7], help=argparse.SUPPRESS)
    ap.add_argument("--fit-estimator", default=None,
                    help="estimator of the fits (default: fit()'s own choice for the scene)")
    a = ap.parse_args()
    if a.grad >= 0:
        print(json.dumps(run_gradients(a.size, a.spp, a.max_depth, a.repeats, bool(a.grad))))
        return
    if a.fit:
        print(json.dumps(run_fit_to_1pct(a.size, a.spp, a.fit, a.fit_steps, a.fit_key, a.fit_estimator)))
        return
    if a.one and a.progressive >= 0:
        print(json.dumps(run_progressive(*a.one, a.size, a.spp, a.max_depth, bool(a.progressive))))
        return
    if a.one:
        print(json.dumps(run_one(*a.one, a.size, a.spp, a.max_depth, a.repeats, a.chunk, a.rr, a.thin)))
        return

    def sub(*extra):
        cmd = [sys.executable, __file__, *extra]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=os.environ)
        return json.loads(out.stdout.strip().splitlines()[-1])

    if a.fit_only:
        fl, fr = fit_rows(a, sub)
        print("\n".join(fl))
        return

    rows = []
    for sc, est in CONFIGS:
        cmd = [sys.executable, __file__, "--one", sc, est, "--size", str(a.size), "--spp", str(a.spp),
               "--max-depth", str(a.max_depth), "--repeats", str(a.repeats), "--chunk", str(a.chunk)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=os.environ)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"  {sc:12s} {est:22s} {r['mpaths_s']:.3f} M paths/s", file=sys.stderr)
    ff = {r["scene"]: r for r in rows if r["estimator"] == "freeflight"}
    lines = [
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, {rows[0]['device']}; "
        f"{a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}, chunk {rows[0]['chunk']} paths, "
        f"median of {a.repeats}.",
        "",
        "| scene | estimator | M paths/s | ms per spp | compile s | peak RSS MB | speed vs cornell_fog freeflight |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rel = r["mpaths_s"] / ff["cornell_fog"]["mpaths_s"]
        lines.append(
            f"| {r['scene']} | {r['estimator']} | {r['mpaths_s']:.3f} | {r['ms_per_spp']:.1f} | "
            f"{r['compile_s']:.1f} | {r['peak_rss_mb']:.0f} | {rel:.2f}x |"
        )
    prog = [sub("--one", "cornell_fog", "freeflight", "--progressive", str(all_cores), "--size", str(a.size),
                "--spp", str(a.spp), "--max-depth", str(a.max_depth)) for all_cores in (0, 1)]
    rows += prog
    one, many = prog
    base = ff["cornell_fog"]["mpaths_s"]
    lines += [
        "",
        f"CLI path (`render_progressive`, one CPU device, groups of 8 chunks): cornell_fog freeflight "
        f"{one['mpaths_s']:.3f} M paths/s, {one['mpaths_s'] / base:.2f}x the single-program row above. "
        f"With every core exposed as a device ({many['devices']}, chunk groups round-robin): "
        f"{many['mpaths_s']:.3f} M paths/s, {many['mpaths_s'] / base:.2f}x.",
    ]
    # Russian roulette and path thinning at max_depth 64
    rr_rows = [sub("--one", sc, est, "--rr", str(rr), "--thin", str(th), "--size", str(a.size), "--spp", str(a.spp),
                   "--max-depth", "64", "--repeats", str(a.repeats), "--chunk", str(a.chunk))
               for sc, est, rr, th in RR_CONFIGS]
    lines += ["", "Deep paths: Russian roulette and path thinning, cornell_fog freeflight, max_depth 64 (same image "
              "size and spp):", "",
              "| rr_depth | thin_depth | M paths/s | ms per spp | speed vs neither |", "|---|---|---|---|---|"]
    for r in rr_rows:
        lines.append(f"| {r['rr_depth'] or 'off'} | {r['thin_depth'] or 'off'} | {r['mpaths_s']:.3f} | "
                     f"{r['ms_per_spp']:.1f} | {r['mpaths_s'] / rr_rows[0]['mpaths_s']:.2f}x |")
    rows += rr_rows
    # gradients: forward-mode Jacobian and reverse mode (with and without checkpointing), own processes
    g = [sub("--grad", str(c), "--size", str(a.grad_size), "--spp", str(a.grad_spp), "--max-depth", str(a.max_depth),
             "--repeats", str(a.repeats)) for c in (0, 1)]
    lines += ["", f"Gradients, cornell_fog freeflight, {a.grad_size}x{a.grad_size}, {a.grad_spp} spp, max_depth "
              f"{a.max_depth} (each in its own process; peak RSS includes compilation):", "",
              "| what | seconds | vs forward render | XLA temp buffers MB |", "|---|---|---|---|",
              f"| forward render | {g[0]['render_s']:.3f} | 1.00x | {g[0]['render_temp_mb']:.1f} |",
              f"| Jacobian, 2 params, forward mode (jacfwd) | {g[0]['jacfwd_s']:.3f} | "
              f"{g[0]['jacfwd_s'] / g[0]['render_s']:.2f}x | {g[0]['jacfwd_temp_mb']:.1f} |",
              f"| reverse-mode grad of the image sum | {g[0]['grad_s']:.3f} | {g[0]['grad_s'] / g[0]['render_s']:.2f}x | "
              f"{g[0]['grad_temp_mb']:.1f} |",
              f"| reverse-mode grad, checkpoint = true | {g[1]['grad_s']:.3f} | {g[1]['grad_s'] / g[0]['render_s']:.2f}x | "
              f"{g[1]['grad_temp_mb']:.1f} |",
              "", f"Peak RSS of the two processes (compilation included): {g[0]['peak_rss_mb']:.0f} and "
              f"{g[1]['peak_rss_mb']:.0f} MB."]
    rows += g
    if not a.skip_fit:
        fl, fr = fit_rows(a, sub)
        lines += [""] + fl
        rows += fr
    table = "\n".join(lines)
    print(table)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.md").write_text(table + "\n")
    (out / "bench.json").write_text(json.dumps(rows, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.6))
    bars = [r for r in rows if "mpaths_s" in r and not r.get("rr_depth") and r.get("max_depth", a.max_depth) == a.max_depth]
    labels = [r["scene"] + "\n" + r["estimator"].replace("+", "+\n") + ("\nall cores" if "devices" in r else "")
              for r in bars]
    ax.bar(labels, [r["mpaths_s"] for r in bars], color="#4477aa")
    ax.tick_params(axis="x", labelsize=6)
    ax.set_ylabel("M paths / s")
    ax.set_title(f"forward render, {a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}")
    fig.tight_layout()
    fig.savefig(out / "bench.png", dpi=120)


if __name__ == "__main__":
    main()
