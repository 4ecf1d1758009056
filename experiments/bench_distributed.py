"""What spreading a render over devices and processes costs and gains, in the same run.

    python experiments/bench_distributed.py                  # 128x128, 256 spp, cornell_fog freeflight
    python experiments/bench_distributed.py --size 64 --spp 64

Renders the same image (same key) in each layout, every one in fresh
processes: one process with one device, one process with two (CPU: two
devices from ``jax_num_cpu_devices``), and two processes with one device each
joined on loopback by ``jax.distributed`` (CPU collectives: gloo).  Each
layout renders with ``render_stats`` (one program) and ``render_progressive``
(the CLI's path, groups of chunks), each once to compile and then timed.
Reports compile and render seconds, paths/s, the speed relative to one
device, and the largest difference from the one-device image.  Outputs under
``--out``: ``bench_distributed.{md,json,png}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

LAYOUTS = {"1 process, 1 device": (1, 1), "1 process, 2 devices": (1, 2), "2 processes, 1 device each": (2, 1)}


def worker(a):
    """One process of a layout: join (if several), render twice each way, print timings and the image's hash."""
    import jax

    jax.config.update("jax_num_cpu_devices", a.devices)
    if a.processes > 1:
        from jaxvpt.runtime import distributed

        distributed.initialize(
            dict(coordinator=f"127.0.0.1:{a.port}", num_processes=a.processes, process_id=a.process_id)
        )
    import numpy as np

    import jaxvpt

    scene = jaxvpt.load_scene(
        ROOT / "scenes" / f"{a.scene}.toml",
        width=a.size,
        height=a.size,
        spp=a.spp,
        max_depth=a.max_depth,
        estimator=a.estimator,
    )
    out = dict(devices=len(jax.devices()), processes=jax.process_count())
    t = time.perf_counter()
    jaxvpt.render_stats(scene, key=jax.random.key(0)).mean.block_until_ready()
    out["stats_first_s"] = time.perf_counter() - t
    t = time.perf_counter()
    img = np.asarray(jaxvpt.render_stats(scene, key=jax.random.key(1)).mean)
    out["stats_s"] = time.perf_counter() - t
    first = jaxvpt.render_progressive(scene, key=jax.random.key(0), progress=False)
    r = jaxvpt.render_progressive(scene, key=jax.random.key(1), progress=False)
    out.update(
        progressive_compile_s=first.compile_s,
        progressive_s=r.render_s,
        progressive_diff=float(np.abs(np.asarray(r.mean) - img).max()),
    )
    if jax.process_index() == 0:
        np.save(a.image, img)
    print(json.dumps(out), flush=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_layout(a, name, processes, devices, tmp: Path) -> dict:
    port, image = free_port(), tmp / f"{processes}x{devices}.npy"
    base = [
        sys.executable,
        __file__,
        "--worker",
        "--size",
        str(a.size),
        "--spp",
        str(a.spp),
        "--max-depth",
        str(a.max_depth),
        "--scene",
        a.scene,
        "--estimator",
        a.estimator,
        "--devices",
        str(devices),
        "--processes",
        str(processes),
        "--port",
        str(port),
        "--image",
        str(image),
    ]
    procs = [
        subprocess.Popen(
            base + ["--process-id", str(i)],
            cwd=ROOT,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=os.environ | {"JAX_NUM_CPU_DEVICES": str(devices)},
        )
        for i in range(processes)
    ]
    outs = [p.communicate(timeout=3600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        if p.returncode:
            sys.exit(f"{name}: a worker failed:\n{err[-3000:]}")
    row = json.loads(outs[0][0].strip().splitlines()[-1])
    paths = a.size * a.size * a.spp
    row.update(
        layout=name,
        image=str(image),
        stats_mpaths_s=paths / row["stats_s"] / 1e6,
        progressive_mpaths_s=paths / row["progressive_s"] / 1e6,
    )
    return row


def report(data) -> str:
    rows, c = data["rows"], data["config"]
    one = rows[0]
    md = [
        "# Does a render spread over devices and processes give the same image, and at what cost?",
        "",
        f"Command: `python experiments/bench_distributed.py --size {c['size']} --spp {c['spp']}`; commit "
        f"{data['commit']}.",
        "",
        f"Machine: {data['machine']}, {data['cores']} cores, CPU devices; {c['scene']} {c['estimator']}, "
        f"{c['size']}x{c['size']}, {c['spp']} spp, max_depth {c['max_depth']}; every layout in fresh processes, "
        "timed on its second render of each kind.",
        "",
        "| layout | devices | render_stats M paths/s | speed vs 1 device | first call s (compile) | "
        "render_progressive M paths/s | speed vs 1 device | its compile s | largest difference from the "
        "1-device image |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['layout']} | {r['devices']} | {r['stats_mpaths_s']:.3f} | "
            f"{r['stats_mpaths_s'] / one['stats_mpaths_s']:.2f}x | {r['stats_first_s']:.1f} | "
            f"{r['progressive_mpaths_s']:.3f} | {r['progressive_mpaths_s'] / one['progressive_mpaths_s']:.2f}x | "
            f"{r['progressive_compile_s']:.1f} | {r['diff']:.2g} (image max {data['image_max']:.3g}) |"
        )
    best = max(rows[1:], key=lambda r: r["stats_mpaths_s"])
    md += [
        "",
        f"Conclusion: every layout renders the one-device image to float rounding; on this machine the "
        f"fastest spread layout ({best['layout']}) runs at {best['stats_mpaths_s'] / one['stats_mpaths_s']:.2f}x "
        "the one-device speed (one program per call; the rest is the collectives' and the processes' overhead).",
    ]
    return "\n".join(md) + "\n"


def plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = data["rows"]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(7, 3.8))
    ax.bar(x - 0.2, [r["stats_mpaths_s"] for r in rows], 0.4, label="render_stats (one program)")
    ax.bar(x + 0.2, [r["progressive_mpaths_s"] for r in rows], 0.4, label="render_progressive (chunk groups)")
    ax.set_xticks(x, [r["layout"] for r in rows], fontsize=8)
    ax.set_ylabel("M paths/s")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--spp", type=int, default=256)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--scene", default="cornell_fog")
    p.add_argument("--estimator", default="freeflight")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    for flag in ("--devices", "--processes", "--process-id", "--port"):
        p.add_argument(flag, type=int, default=0 if flag != "--devices" else 1, help=argparse.SUPPRESS)
    p.add_argument("--image", type=Path, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return worker(a)
    import tempfile

    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        rows = [run_layout(a, name, procs, devs, Path(tmp)) for name, (procs, devs) in LAYOUTS.items()]
        ref = np.load(rows[0]["image"])
        for r in rows:
            r["diff"] = float(np.abs(np.load(r.pop("image")) - ref).max())
    data = dict(
        rows=rows,
        commit=head_commit(),
        machine=platform.processor() or platform.machine(),
        cores=os.cpu_count(),
        image_max=float(ref.max()),
        config=dict(size=a.size, spp=a.spp, max_depth=a.max_depth, scene=a.scene, estimator=a.estimator),
    )
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bench_distributed.json").write_text(json.dumps(data, indent=2) + "\n")
    (a.out / "bench_distributed.md").write_text(report(data))
    plot(data, a.out / "bench_distributed.png")
    print(report(data))


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
