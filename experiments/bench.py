"""Benchmark: forward paths/s per estimator, roulette, gradients, and what a user waits for.

    python experiments/bench.py                 # 128x128, 64 spp, max_depth 8 (gradient rows 64x64, 16 spp)
    python experiments/bench.py --spp 16 --size 64 --repeats 2 --skip-e2e   # quicker
    python experiments/bench.py --e2e-only      # jaxvpt render / jaxvpt fit end to end, cold and warm

Each configuration runs in its own process (so peak memory is its own) and
is timed as the median of ``--repeats`` renders after compilation.  Prints a
markdown table and writes it with a plot to ``experiments/results/``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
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
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

CONFIGS = [
    ("cornell_fog", "freeflight"),
    ("cornell_fog", "seed"),
    ("cornell_fog", "transmittance-branch"),
    ("cornell_fog", "equiangular"),
    ("cornell_fog", "freeflight+equiangular"),
    ("height_fog", "freeflight"),
    ("height_fog", "freeflight+equiangular"),
    ("nofog", "freeflight"),
    ("nofog", "seed"),
]
# deep paths (max_depth 64): Russian roulette and path thinning, (rr_depth, thin_depth)
RR_CONFIGS = [
    ("cornell_fog", "freeflight", 0, 0),
    ("cornell_fog", "freeflight", 4, 0),
    ("cornell_fog", "freeflight", 0, 8),
    ("cornell_fog", "freeflight", 4, 8),
]


def run_one(scene_name, estimator, size, spp, depth, repeats, chunk, rr_depth=0, thin_depth=0):
    import jax

    import jaxvpt
    from jaxvpt.rendering.images import lower_render

    kw = dict(
        width=size, height=size, spp=spp, max_depth=depth, estimator=estimator, rr_depth=rr_depth, thin_depth=thin_depth
    )
    if chunk:
        kw["chunk"] = chunk
    scene = jaxvpt.load_scene(ROOT / "scenes" / f"{scene_name}.toml", **kw)
    key = jax.random.key(0)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    compiled = lower_render(scene, key).compile()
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
        scene=scene_name,
        estimator=estimator,
        size=size,
        spp=spp,
        max_depth=depth,
        chunk=scene.chunk,
        rr_depth=rr_depth,
        thin_depth=thin_depth,
        compile_s=compile_s,
        render_s=dt,
        mpaths_s=paths / dt / 1e6,
        ms_per_spp=dt / spp * 1e3,
        peak_rss_mb=rss1 / 1024,
        rss_growth_mb=(rss1 - rss0) / 1024,
        device=str(jax.devices()[0]),
    )


def run_gradients(size, spp, depth, repeats, checkpoint):
    """Forward render, forward-mode Jacobian (2 params) and reverse-mode gradient, same settings.

    Peak RSS is this process's (it runs alone): compile plus the largest run.
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxvpt

    scene = jaxvpt.load_scene(
        ROOT / "scenes" / "cornell_fog.toml", width=size, height=size, spp=spp, max_depth=depth, checkpoint=checkpoint
    )

    def img(p, k):
        s = eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t), scene, (p[0], p[1]))
        return jaxvpt.render(s, key=k)

    p0 = jnp.array([float(scene.medium.sigma_s), float(scene.medium.sigma_t)], jnp.float32)
    fns = dict(
        render=jax.jit(img), jacfwd=jax.jit(jax.jacfwd(img)), grad=jax.jit(jax.grad(lambda p, k: img(p, k).sum()))
    )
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


FIT_TARGET_SPP, FIT_TARGET_DEPTH = 4096, 64


def fit_target(scene, size):
    """The deep, high-spp target of the fit rows, cached as EXR (the same cache as fit_fog.py)."""
    import jax

    import jaxvpt
    from jaxvpt import io

    path = HERE / "results" / "fit_targets" / f"cornell_fog_{size}x{size}_spp{FIT_TARGET_SPP}_d{FIT_TARGET_DEPTH}.exr"
    if path.exists():
        return io.read_exr(path)[..., :3]
    img = jaxvpt.render(
        scene,
        key=jax.random.key(2024),
        spp=FIT_TARGET_SPP,
        max_depth=FIT_TARGET_DEPTH,
        estimator="freeflight+equiangular",
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_exr(path, img)
    return io.read_exr(path)[..., :3]


FIT_START = "sigma_s=1.5e-3,sigma_t=3e-3"  # about 2x and 3x the truth


def timed_command(cmd, env, cwd=None):
    """Wall seconds of a fresh process, its peak RSS (MB, from GNU time where present) and output
    (``cwd``: where it runs; ``python -m`` imports from there first)."""
    time_bin = "/usr/bin/time"
    use_time = os.path.exists(time_bin)
    full = [time_bin, "-f", "RSS_KB %M"] + cmd if use_time else cmd
    t0 = time.perf_counter()
    out = subprocess.run(full, capture_output=True, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - t0
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    rss = [int(line.split()[1]) / 1024 for line in out.stderr.splitlines() if line.startswith("RSS_KB")]
    return wall, (rss[-1] if rss else None), out.stdout


def end_to_end_rows(a):
    """What a user waits for, each in a fresh process: ``jaxvpt render`` (the README's
    first command) and ``jaxvpt fit`` of a 64x64 target with the unmodified scene file,
    with an empty compilation cache (cold) and then again (warm); warm fits at looser
    tolerances too."""
    import tempfile

    import jaxvpt

    scene = jaxvpt.load_scene(ROOT / "scenes" / "cornell_fog.toml", width=64, height=64)
    target = fit_target(scene, 64)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "JAXVPT_CACHE_DIR": str(Path(tmp) / "cache")}
        target_path = Path(tmp) / "target.exr"
        from jaxvpt import io

        io.write_exr(target_path, target)
        render = ["jaxvpt", "render", str(ROOT / "scenes" / "cornell_fog.toml"), "-o", str(Path(tmp) / "r.exr"), "-q"]
        for state in ("cold", "warm"):
            wall, rss, out = timed_command(render, env)
            last = out.strip().splitlines()[-1]
            rows.append(dict(what="render", cache=state, wall_s=wall, peak_rss_mb=rss, line=last))
        runs = [("cold", 0.005), ("warm", 0.005), ("warm", 0.01), ("warm", 0.02)]
        for state, tol in runs:
            js = Path(tmp) / f"fit_{state}_{tol}.json"
            cmd = [
                "jaxvpt",
                "fit",
                str(target_path),
                "--scene",
                str(ROOT / "scenes" / "cornell_fog.toml"),
                "--init",
                FIT_START,
                "--tol",
                str(tol),
                "--json",
                str(js),
                "--no-progress",
            ]
            wall, rss, _ = timed_command(cmd, env)
            r = json.loads(js.read_text())
            rows.append(
                dict(
                    what="fit",
                    cache=state,
                    tol=tol,
                    wall_s=wall,
                    peak_rss_mb=rss,
                    timings=r["timings"],
                    iterations=r["iterations"],
                    result=r["result"],
                    estimator=r["estimator"],
                    err_s=r["values"]["sigma_s"] / 0.8e-3 - 1,
                    err_t=r["values"]["sigma_t"] / 1e-3 - 1,
                    total_s=r["total_stderr"]["sigma_s"] / r["values"]["sigma_s"],
                    total_t=r["total_stderr"]["sigma_t"] / r["values"]["sigma_t"],
                )
            )
    return rows


def end_to_end_lines(rows):
    lines = [
        "# What a user waits for: `jaxvpt render` and `jaxvpt fit` from process start",
        "",
        f"Command: `python experiments/bench.py --e2e-only`; commit {head_commit()}; "
        f"{platform.machine()}, {os.cpu_count()} cores, jax {importlib.metadata.version('jax')}.",
        "",
        "End to end, each in a fresh process (wall from process start to output written; compilation cache "
        "empty for 'cold', filled by the run before for 'warm'):",
        "",
        "| command | cache | wall s | peak RSS MB | output |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        if r["what"] == "render":
            lines.append(
                f"| `jaxvpt render scenes/cornell_fog.toml -o r.exr` | {r['cache']} | {r['wall_s']:.1f} | "
                f"{r['peak_rss_mb'] or float('nan'):.0f} | {r['line']} |"
            )
    lines += [
        "",
        f"`jaxvpt fit TARGET_64x64.exr --scene scenes/cornell_fog.toml --init {FIT_START} --tol TOL` (truth "
        "0.8e-3 / 1e-3; the target: 4096 spp, max_depth 64):",
        "",
        "| cache | tol | wall s | peak RSS MB | trace s | compile s | load s | solve s | iterations | error "
        "sigma_s / sigma_t | reported error |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["what"] == "fit":
            t = r["timings"]
            lines.append(
                f"| {r['cache']} | {r['tol']} | {r['wall_s']:.1f} | {r['peak_rss_mb'] or float('nan'):.0f} | "
                f"{t['trace'] + t['lower']:.2f} | {t['compile']:.2f} | {t['cache_load']:.2f} | {t['solve']:.1f} | "
                f"{r['iterations']} | {r['err_s']:+.2%} / {r['err_t']:+.2%} | "
                f"{r['total_s']:.2%} / {r['total_t']:.2%} |"
            )
    fits = {(r["cache"], r["tol"]): r for r in rows if r["what"] == "fit"}
    cold, warm = fits.get(("cold", 0.005)), fits.get(("warm", 0.005))
    if cold and warm:
        t = cold["timings"]
        lines += [
            "",
            f"Conclusion: from an empty cache the default fit spends {t['trace'] + t['lower']:.1f} s tracing and "
            f"{t['compile']:.1f} s compiling; the filled cache removes both (the step loads in "
            f"{warm['timings']['cache_load']:.1f} s), and what is left is the solve, "
            f"{warm['timings']['solve']:.1f} s for {warm['iterations']} iterations.",
        ]
    return lines


def run_progressive(scene_name, estimator, size, spp, depth, all_cores):
    """``render_progressive`` (the CLI's path) on one CPU device, or with every
    core exposed as a device (``all_cores``; each chunk group one program over them)."""
    if all_cores:
        from jaxvpt.cli import use_all_cpu_cores

        use_all_cpu_cores()
    import jax

    import jaxvpt

    scene = jaxvpt.load_scene(
        ROOT / "scenes" / f"{scene_name}.toml", width=size, height=size, spp=spp, max_depth=depth, estimator=estimator
    )
    jaxvpt.render_progressive(scene, key=jax.random.key(0), progress=False)  # the first call compiles
    r = jaxvpt.render_progressive(scene, key=jax.random.key(1), progress=False)
    return dict(
        scene=scene_name,
        estimator=estimator,
        devices=len(jax.devices()),
        compile_s=r.compile_s,
        render_s=r.render_s,
        mpaths_s=size * size * spp / r.render_s / 1e6,
    )


def write_e2e(a):
    rows = end_to_end_rows(a)
    lines = end_to_end_lines(rows)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_e2e.md").write_text("\n".join(lines) + "\n")
    (out / "bench_e2e.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("\n".join(lines))
    return lines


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
    ap.add_argument("--grad-size", type=int, default=64, help="image size of the gradient rows (default 64)")
    ap.add_argument("--grad-spp", type=int, default=16, help="spp of the gradient rows (default 16)")
    ap.add_argument("--skip-e2e", action="store_true", help="skip the end-to-end render and fit rows")
    ap.add_argument("--e2e-only", action="store_true", help="only the end-to-end rows (bench_e2e.{md,json})")
    a = ap.parse_args()
    if a.grad >= 0:
        print(json.dumps(run_gradients(a.size, a.spp, a.max_depth, a.repeats, bool(a.grad))))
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

    if a.e2e_only:
        write_e2e(a)
        return

    rows = []
    for sc, est in CONFIGS:
        cmd = [
            sys.executable,
            __file__,
            "--one",
            sc,
            est,
            "--size",
            str(a.size),
            "--spp",
            str(a.spp),
            "--max-depth",
            str(a.max_depth),
            "--repeats",
            str(a.repeats),
            "--chunk",
            str(a.chunk),
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=os.environ)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"  {sc:12s} {est:22s} {r['mpaths_s']:.3f} M paths/s", file=sys.stderr)
    ff = {r["scene"]: r for r in rows if r["estimator"] == "freeflight"}
    lines = [
        "# How fast does jaxvpt render, per scene, estimator, walk and derivative?",
        "",
        f"Command: `python experiments/bench.py {' '.join(sys.argv[1:])}`".rstrip() + f"; commit {head_commit()}.",
        "",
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
    prog = [
        sub(
            "--one",
            "cornell_fog",
            "freeflight",
            "--progressive",
            str(all_cores),
            "--size",
            str(a.size),
            "--spp",
            str(a.spp),
            "--max-depth",
            str(a.max_depth),
        )
        for all_cores in (0, 1)
    ]
    rows += prog
    one, many = prog
    base = ff["cornell_fog"]["mpaths_s"]
    lines += [
        "",
        f"CLI path (`render_progressive`, one CPU device, groups of 8 chunks): cornell_fog freeflight "
        f"{one['mpaths_s']:.3f} M paths/s, {one['mpaths_s'] / base:.2f}x the single-program row above. "
        f"With every core exposed as a device ({many['devices']}, each chunk group one program over them): "
        f"{many['mpaths_s']:.3f} M paths/s, {many['mpaths_s'] / base:.2f}x.",
    ]
    # Russian roulette and path thinning at max_depth 64
    rr_rows = [
        sub(
            "--one",
            sc,
            est,
            "--rr",
            str(rr),
            "--thin",
            str(th),
            "--size",
            str(a.size),
            "--spp",
            str(a.spp),
            "--max-depth",
            "64",
            "--repeats",
            str(a.repeats),
            "--chunk",
            str(a.chunk),
        )
        for sc, est, rr, th in RR_CONFIGS
    ]
    lines += [
        "",
        "Deep paths: Russian roulette and path thinning, cornell_fog freeflight, max_depth 64 (same image "
        "size and spp):",
        "",
        "| rr_depth | thin_depth | M paths/s | ms per spp | speed vs neither |",
        "|---|---|---|---|---|",
    ]
    for r in rr_rows:
        lines.append(
            f"| {r['rr_depth'] or 'off'} | {r['thin_depth'] or 'off'} | {r['mpaths_s']:.3f} | "
            f"{r['ms_per_spp']:.1f} | {r['mpaths_s'] / rr_rows[0]['mpaths_s']:.2f}x |"
        )
    rows += rr_rows
    # gradients: forward-mode Jacobian and reverse mode (with and without checkpointing), own processes
    g = [
        sub(
            "--grad",
            str(c),
            "--size",
            str(a.grad_size),
            "--spp",
            str(a.grad_spp),
            "--max-depth",
            str(a.max_depth),
            "--repeats",
            str(a.repeats),
        )
        for c in (0, 1)
    ]
    lines += [
        "",
        f"Gradients, cornell_fog freeflight, {a.grad_size}x{a.grad_size}, {a.grad_spp} spp, max_depth "
        f"{a.max_depth} (each in its own process; peak RSS includes compilation):",
        "",
        "| what | seconds | vs forward render | XLA temp buffers MB |",
        "|---|---|---|---|",
        f"| forward render | {g[0]['render_s']:.3f} | 1.00x | {g[0]['render_temp_mb']:.1f} |",
        f"| Jacobian, 2 params, forward mode (jacfwd) | {g[0]['jacfwd_s']:.3f} | "
        f"{g[0]['jacfwd_s'] / g[0]['render_s']:.2f}x | {g[0]['jacfwd_temp_mb']:.1f} |",
        f"| reverse-mode grad of the image sum | {g[0]['grad_s']:.3f} | {g[0]['grad_s'] / g[0]['render_s']:.2f}x | "
        f"{g[0]['grad_temp_mb']:.1f} |",
        f"| reverse-mode grad, checkpoint = true | {g[1]['grad_s']:.3f} | {g[1]['grad_s'] / g[0]['render_s']:.2f}x | "
        f"{g[1]['grad_temp_mb']:.1f} |",
        "",
        f"Peak RSS of the two processes (compilation included): {g[0]['peak_rss_mb']:.0f} and "
        f"{g[1]['peak_rss_mb']:.0f} MB.",
    ]
    rows += g
    fastest = max((r for r in rows[: len(CONFIGS)] if r["scene"] == "cornell_fog"), key=lambda r: r["mpaths_s"])
    deep = max(rr_rows, key=lambda r: r["mpaths_s"])
    lines += [
        "",
        f"Conclusion: on cornell_fog `{fastest['estimator']}` traces the most paths per second "
        f"({fastest['mpaths_s']:.2f} M/s; the estimators differ in variance too, see accuracy_vs_time.md); "
        f"at depth 64, rr_depth {deep['rr_depth'] or 'off'} with thin_depth {deep['thin_depth'] or 'off'} is "
        f"{deep['mpaths_s'] / rr_rows[0]['mpaths_s']:.1f}x as fast as neither; a forward-mode Jacobian costs "
        f"{g[0]['jacfwd_s'] / g[0]['render_s']:.1f}x a render and a reverse-mode gradient "
        f"{g[0]['grad_s'] / g[0]['render_s']:.1f}x ({g[1]['grad_s'] / g[0]['render_s']:.1f}x with checkpointing).",
    ]
    if not a.skip_e2e:
        lines += [""] + write_e2e(a)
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
    bars = [
        r for r in rows if "mpaths_s" in r and not r.get("rr_depth") and r.get("max_depth", a.max_depth) == a.max_depth
    ]
    labels = [
        r["scene"] + "\n" + r["estimator"].replace("+", "+\n") + ("\nall cores" if "devices" in r else "") for r in bars
    ]
    ax.bar(labels, [r["mpaths_s"] for r in bars], color="#4477aa")
    ax.tick_params(axis="x", labelsize=6)
    ax.set_ylabel("M paths / s")
    ax.set_title(f"forward render, {a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}")
    fig.tight_layout()
    fig.savefig(out / "bench.png", dpi=120)


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
