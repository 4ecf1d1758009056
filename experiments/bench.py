"""Forward-render benchmark: paths/s, ms per spp, compile time, peak memory.

    python experiments/bench.py                 # 128x128, 64 spp, max_depth 8
    python experiments/bench.py --spp 16 --size 64 --repeats 2   # quicker

Each configuration runs in its own process (so peak memory is its own) and
is timed as the median of ``--repeats`` renders after compilation.  Prints a
markdown table and writes it with a plot to ``experiments/results/``.
"""

from __future__ import annotations

import argparse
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
CONFIGS = [("cornell_fog", "freeflight"), ("cornell_fog", "seed"), ("nofog", "freeflight"), ("nofog", "seed")]


def run_one(scene_name, estimator, size, spp, depth, repeats, chunk):
    import jax

    import jaxvpt
    from jaxvpt.render import _render_stats

    kw = dict(width=size, height=size, spp=spp, max_depth=depth, estimator=estimator)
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
        scene=scene_name, estimator=estimator, size=size, spp=spp, max_depth=depth, chunk=scene.chunk,
        compile_s=compile_s, render_s=dt, mpaths_s=paths / dt / 1e6, ms_per_spp=dt / spp * 1e3,
        peak_rss_mb=rss1 / 1024, rss_growth_mb=(rss1 - rss0) / 1024, device=str(jax.devices()[0]),
    )


def run_progressive(scene_name, estimator, size, spp, depth):
    """The CLI's path: host-driven chunk groups spread over all cores."""
    from jaxvpt.cli import use_all_cpu_cores

    use_all_cpu_cores()
    import jax

    import jaxvpt

    scene = jaxvpt.load_scene(ROOT / "scenes" / f"{scene_name}.toml", width=size, height=size, spp=spp,
                              max_depth=depth, estimator=estimator)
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
    ap.add_argument("--progressive", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one and a.progressive:
        print(json.dumps(run_progressive(*a.one, a.size, a.spp, a.max_depth)))
        return
    if a.one:
        print(json.dumps(run_one(*a.one, a.size, a.spp, a.max_depth, a.repeats, a.chunk)))
        return
    rows = []
    for sc, est in CONFIGS:
        cmd = [sys.executable, __file__, "--one", sc, est, "--size", str(a.size), "--spp", str(a.spp),
               "--max-depth", str(a.max_depth), "--repeats", str(a.repeats), "--chunk", str(a.chunk)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=os.environ)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"  {sc:12s} {est:10s} {r['mpaths_s']:.3f} M paths/s", file=sys.stderr)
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
    cmd = [sys.executable, __file__, "--one", "cornell_fog", "freeflight", "--progressive", "--size", str(a.size),
           "--spp", str(a.spp), "--max-depth", str(a.max_depth)]
    pr = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1])
    rows.append(pr)
    lines += [
        "",
        f"CLI path (`render_progressive`, chunk groups spread over {pr['devices']} CPU devices, one per core): "
        f"cornell_fog freeflight {pr['mpaths_s']:.3f} M paths/s, "
        f"{pr['mpaths_s'] / ff['cornell_fog']['mpaths_s']:.2f}x the single-program row above "
        f"(compile {pr['compile_s']:.1f} s: one executable per device).",
    ]
    table = "\n".join(lines)
    print(table)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.md").write_text(table + "\n")
    (out / "bench.json").write_text(json.dumps(rows, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.4))
    labels = [f"{r['scene']}\n{r['estimator']}" + ("\nall cores" if "devices" in r else "") for r in rows]
    ax.bar(labels, [r["mpaths_s"] for r in rows], color=["#4477aa", "#66ccee", "#228833", "#ccbb44", "#aa3377"])
    ax.set_ylabel("M paths / s")
    ax.set_title(f"forward render, {a.size}x{a.size}, {a.spp} spp, max_depth {a.max_depth}")
    fig.tight_layout()
    fig.savefig(out / "bench.png", dpi=120)


if __name__ == "__main__":
    main()
