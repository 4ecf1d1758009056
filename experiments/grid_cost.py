"""What a density grid costs: render speed of ``blobs`` by majorant-grid size against
homogeneous fog, and one forward-mode derivative against its render, same run.

    python experiments/grid_cost.py              # ~5 min on 2 cores
    python experiments/grid_cost.py --repeats 5 --size 32

Renders ``blobs`` (16^3 density grid) with majorant grids of 1, 2, 4, 8 and 16 cells per
axis and ``cornell_fog`` (homogeneous) at ``--size``^2, ``--spp``, ``max_depth`` 8, each
compiled once (trace and compile timed apart) and then rendered ``--repeats`` times,
interleaved across configurations.  The derivative row is ``jax.jvp`` of the ``blobs``
render (default majorants) along every voxel at once, the gradient rows ``jax.grad`` of the
image's sum with respect to every voxel (``gradients = "reverse"``: walks replayed), with
the bounces' intermediates stored or recomputed (``checkpoint``), also at the settings of
the multi-view fit (4 spp, depth 64, Russian roulette after 3 bounces).
Writes ``--out/grid_cost.{md,json,png}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402

CELLS = (1, 2, 4, 8, 16)
FIT_RENDER = "fit settings (4 spp, depth 64, roulette after 3): blobs render"


def programs(size: int, spp: int):
    """name -> (function of a key, scene): the renders and the jvp."""
    kw = dict(width=size, height=size, spp=spp, max_depth=8)
    out = {}
    blobs = jaxvpt.load_scene("blobs", **kw)
    for c in CELLS:
        s = dataclasses.replace(blobs, medium=dataclasses.replace(blobs.medium, majorant_cells=(c, c, c)))
        out[f"blobs, majorants {c}^3"] = (lambda s, k: jaxvpt.render(s, key=k), s)
    out["blobs, default majorants"] = (lambda s, k: jaxvpt.render(s, key=k), blobs)
    out["cornell_fog (homogeneous)"] = (lambda s, k: jaxvpt.render(s, key=k), jaxvpt.load_scene("cornell_fog", **kw))

    def jvp(s, k):
        f = lambda rho: jaxvpt.render(dataclasses.replace(s, medium=dataclasses.replace(s.medium, density=rho)),  # noqa: E731
                                      key=k)
        return jax.jvp(f, (s.medium.density,), (jnp.ones_like(s.medium.density),))
    out["blobs, jvp along every voxel"] = (jvp, blobs)
    rev = dataclasses.replace(blobs, medium=dataclasses.replace(blobs.medium, gradients="reverse"))

    def grad(s, k):  # the gradient of the image's sum with respect to every voxel, by replay
        f = lambda rho: jaxvpt.render(dataclasses.replace(s, medium=dataclasses.replace(s.medium, density=rho)),  # noqa: E731
                                      key=k).sum()
        return jax.grad(f)(s.medium.density)
    out["blobs, reverse-mode gradient in every voxel"] = (grad, rev)
    out["blobs, reverse-mode gradient, checkpointed"] = (grad, rev.replace(checkpoint=True))
    # the multi-view fit's settings (jaxvpt.VolumeConfig: 4 spp, Russian roulette after 3 bounces, depth 64)
    fit = jaxvpt.load_scene("blobs", width=size, height=size, spp=4, max_depth=64, rr_depth=3)
    fit_rev = dataclasses.replace(fit, medium=dataclasses.replace(fit.medium, gradients="reverse"))
    out[FIT_RENDER] = (lambda s, k: jaxvpt.render(s, key=k), fit)
    out["fit settings: reverse-mode gradient"] = (grad, fit_rev)
    out["fit settings: reverse-mode gradient, checkpointed"] = (grad, fit_rev.replace(checkpoint=True))
    return out


def program_memory(exe) -> float:
    """XLA's plan for the program's memory: temporaries, arguments and outputs (MB)."""
    m = exe.memory_analysis()
    if m is None:
        return float("nan")
    return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    commit = head_commit()
    compiled, rows = {}, {}
    for name, (fn, scene) in programs(a.size, a.spp).items():
        t0 = time.perf_counter()
        lowered = jax.jit(fn).lower(scene, jax.random.key(0))
        t1 = time.perf_counter()
        compiled[name] = (lowered.compile(), scene)
        rows[name] = dict(trace_s=t1 - t0, compile_s=time.perf_counter() - t1, run_s=[],
                          memory_mb=program_memory(compiled[name][0]))
        print(name, f"traced in {rows[name]['trace_s']:.1f} s, compiled in {rows[name]['compile_s']:.1f} s", flush=True)
    for i in range(a.repeats + 1):  # (the first round warms up and is dropped)
        for name, (exe, scene) in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(exe(scene, jax.random.key(i + 1)))
            if i:
                rows[name]["run_s"].append(time.perf_counter() - t)
    paths = a.size * a.size * a.spp
    homog = statistics.median(rows["cornell_fog (homogeneous)"]["run_s"])
    render = statistics.median(rows["blobs, default majorants"]["run_s"])
    fit_render = statistics.median(rows[FIT_RENDER]["run_s"])
    command = "python experiments/grid_cost.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = ["# What a density grid costs", "",
             f"Command: `{command.strip()}` (commit {commit}); {os.cpu_count()} cores, {jax.devices()[0].platform}; "
             f"{a.size}x{a.size}, {a.spp} spp, max_depth 8; run times are medians of {a.repeats} interleaved repeats.",
             "", "| program | trace s | compile s | run s | M paths/s | run / homogeneous | run / grid render | "
             "memory MB (XLA's plan) |", "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        t = statistics.median(r["run_s"])
        r["median_s"] = t
        fit = name.startswith("fit settings")  # (against the render at the fit's settings; 4 spp)
        n = a.size * a.size * 4 if fit else paths
        lines.append(f"| {name} | {r['trace_s']:.2f} | {r['compile_s']:.1f} | {t:.3f} | {n / t / 1e6:.3f} | "
                     f"{'-' if fit else f'{t / homog:.1f}x'} | {t / (fit_render if fit else render):.2f}x | "
                     f"{r['memory_mb']:.0f} |")
    lines += ["", "Rows from 'fit settings' are at 4 spp, depth 64 with Russian roulette after 3 bounces (the "
              "multi-view fit's), their last ratio against the render at those settings."]
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "grid_cost.md").write_text("\n".join(lines) + "\n")
    (a.out / "grid_cost.json").write_text(json.dumps(dict(command=command, commit=commit, size=a.size, spp=a.spp,
                                                          rows=rows), indent=1))
    plot(rows, paths, a.out / "grid_cost.png")
    print("\n".join(lines))
    return 0


def plot(rows, paths, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ts = [rows[f"blobs, majorants {c}^3"]["median_s"] for c in CELLS]
    ax.plot(CELLS, [paths / t / 1e6 for t in ts], "o-", label="blobs (16^3 grid)")
    ax.axhline(paths / rows["cornell_fog (homogeneous)"]["median_s"] / 1e6, color="k", ls="--", label="homogeneous")
    ax.set(xscale="log", yscale="log", xlabel="majorant cells per axis", ylabel="M paths / s",
           title="Density grid render speed")
    ax.set_xticks(CELLS, [str(c) for c in CELLS])
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
