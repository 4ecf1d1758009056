"""What XLA's CPU compiler options cost and save, end to end.

Each option set runs ``jaxvpt fit`` of the 64x64 bench target from an empty
compilation cache in a fresh process (so tracing, compiling and the solve all
count), and ``jaxvpt render`` of the README's scene (its compile and paths/s),
with the settings in its environment (``XLA_FLAGS``, ``JAX_OPTIMIZATION_LEVEL``, ...).
The sets are interleaved over rounds so that a change of the machine's speed
hits all of them alike.  Prints a table,
writes ``results/compile_options.{md,json,png}``.

    python experiments/compile_options.py [--rounds 2] [--sets default,O1,...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

TARGET = HERE / "results" / "fit_targets" / "cornell_fog_64x64_spp4096_d64.exr"
SCENE = ROOT / "scenes" / "cornell_fog.toml"
START = "sigma_s=1.5e-3,sigma_t=3e-3"

SETS = {  # name -> environment (XLA's flags; JAX's own optimization settings)
    "default": {},
    "O1": {"XLA_FLAGS": "--xla_backend_optimization_level=1"},
    "O0": {"XLA_FLAGS": "--xla_backend_optimization_level=0"},
    "no-expensive-passes": {"XLA_FLAGS": "--xla_llvm_disable_expensive_passes=true"},
    "O1+no-expensive": {"XLA_FLAGS": "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"},
    "no-fusion-emitters": {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=false"},
    "codegen-split-8": {"XLA_FLAGS": "--xla_cpu_parallel_codegen_split_count=8"},
    "jax-O1": {"JAX_OPTIMIZATION_LEVEL": "O1"},
    "effort-1": {"JAX_EXEC_TIME_OPTIMIZATION_EFFORT": "-1"},
}


def _env_text(env: dict) -> str:
    return " ".join(f"{k}={v!r}" if " " in v else f"{k}={v}" for k, v in env.items()) or "(none)"


def _run(cmd, flags: dict, cache: Path):
    env = {**os.environ, "JAXVPT_CACHE_DIR": str(cache), **flags}
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed with {_env_text(flags)}:\n{out.stderr[-2000:]}")
    return time.perf_counter() - t0, out


def fit_row(flags: dict, tmp: Path) -> dict:
    """A cold ``jaxvpt fit`` (fresh cache): wall and the fit's own timings."""
    js = tmp / "fit.json"
    cmd = ["jaxvpt", "fit", str(TARGET), "--scene", str(SCENE), "--init", START, "--json", str(js), "--no-progress"]
    wall, _ = _run(cmd, flags, tmp / "cache-fit")
    r = json.loads(js.read_text())
    t = r["timings"]
    return dict(
        fit_wall_s=wall,
        fit_trace_s=t["trace"] + t["lower"],
        fit_compile_s=t["compile"],
        fit_solve_s=t["solve"],
        iterations=r["iterations"],
        renders=r.get("renders"),
        err_s=r["values"]["sigma_s"] / 0.8e-3 - 1,
        err_t=r["values"]["sigma_t"] / 1e-3 - 1,
    )


def render_row(flags: dict, tmp: Path) -> dict:
    """A cold ``jaxvpt render`` of the README's scene: wall, compile and paths/s (from its last line)."""
    cmd = ["jaxvpt", "render", str(SCENE), "-o", str(tmp / "r.exr"), "-q"]
    wall, out = _run(cmd, flags, tmp / "cache-render")
    m = re.search(r"compile ([0-9.]+) s, render ([0-9.]+) s, ([0-9.]+) M paths/s", out.stdout)
    if m is None:
        raise RuntimeError(f"unexpected output of jaxvpt render: {out.stdout[-500:]}")
    return dict(render_wall_s=wall, render_compile_s=float(m[1]), render_s=float(m[2]), mpaths_s=float(m[3]))


def measure(names, rounds: int) -> dict:
    runs = {n: [] for n in names}
    for i in range(rounds):
        for n in names if i % 2 == 0 else names[::-1]:
            with tempfile.TemporaryDirectory() as tmp:
                row = {**fit_row(SETS[n], Path(tmp)), **render_row(SETS[n], Path(tmp))}
            runs[n].append(row)
            print(
                f"round {i + 1} {n}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items() if isinstance(v, float)),
                flush=True,
            )
    return runs


def summary(runs) -> dict:
    keys = [k for k, v in next(iter(runs.values()))[0].items() if isinstance(v, (int, float)) and v is not None]
    return {n: {k: statistics.median(r[k] for r in rs) for k in keys} for n, rs in runs.items()}


def lines(med, runs, rounds) -> list[str]:
    base = med["default"]
    out = [
        "# XLA's CPU compiler options, end to end",
        "",
        f"Command: `python experiments/compile_options.py --rounds {rounds} --sets {','.join(med)}`; "
        f"commit {head_commit()}; "
        f"{platform.machine()}, {os.cpu_count()} cores.  Each cell: median over {rounds} rounds, the sets "
        "interleaved; every run in a fresh process with an empty compilation cache.",
        "",
        "Fit: `jaxvpt fit` of the 64x64 bench target from the bench's start (its own timings).  Render: "
        "`jaxvpt render scenes/cornell_fog.toml` (256x256, the scene's settings).",
        "",
        "| settings | fit wall s | trace s | compile s | solve s | iterations | solve vs default | "
        "render wall s | render compile s | Mpaths/s | paths/s vs default |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n, m in med.items():
        out.append(
            f"| {n}: `{_env_text(SETS[n])}` | {m['fit_wall_s']:.1f} | {m['fit_trace_s']:.1f} | "
            f"{m['fit_compile_s']:.1f} | {m['fit_solve_s']:.1f} | {m['iterations']:.0f} | "
            f"{m['fit_solve_s'] / m['iterations'] / (base['fit_solve_s'] / base['iterations']):.2f} | "
            f"{m['render_wall_s']:.1f} | {m['render_compile_s']:.1f} | {m['mpaths_s']:.2f} | "
            f"{m['mpaths_s'] / base['mpaths_s']:.2f} |"
        )
    out += ["", "'solve vs default' compares the solve's seconds per iteration."]
    return out


def plot(med, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(med)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    bottom = [0.0] * len(names)
    for part, label in (("fit_trace_s", "trace"), ("fit_compile_s", "XLA compile"), ("fit_solve_s", "solve")):
        vals = [med[n][part] for n in names]
        ax.barh(names, vals, left=bottom, label=label)
        bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_xlabel("seconds (cold jaxvpt fit, 64x64)")
    ax.invert_yaxis()
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--sets", default=",".join(SETS), help="comma-separated names of option sets")
    ap.add_argument("--out", default=str(HERE / "results"))
    a = ap.parse_args()
    names = a.sets.split(",")
    unknown = [n for n in names if n not in SETS]
    if unknown:
        ap.error(f"unknown option sets {unknown}; choose from {', '.join(SETS)}")
    if "default" not in names:
        names = ["default"] + names
    if not TARGET.exists():  # (bench.py's fit target: rendered once, then kept)
        from bench import fit_target

        import jaxvpt

        fit_target(jaxvpt.load_scene(SCENE, width=64, height=64), 64)
    runs = measure(names, a.rounds)
    med = summary(runs)
    text = lines(med, runs, a.rounds)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compile_options.md").write_text("\n".join(text) + "\n")
    (out / "compile_options.json").write_text(json.dumps(runs, indent=2) + "\n")
    plot(med, out / "compile_options.png")
    print("\n".join(text))


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
