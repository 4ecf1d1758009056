"""Stratified against independent sampling: pixel variance at equal spp, and speed.

    python experiments/sampler_variance.py          # 32x32, 16 and 64 spp, max_depth 8, 24 renders each (~2 min)

For each scene and spp, 24 renders with independent keys per sampler give the
per-pixel variance (mean over pixels and channels); the speed is the median of
3 timed renders at 128x128, 64 spp, after one compiling call.  Efficiency (the
inverse of variance x time) is their product.  Prints a markdown table and
writes ``results/sampler_variance.{md,json}``.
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

import jaxvpt

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402


def seconds(scene, n=3):
    jax.block_until_ready(jaxvpt.render(scene, key=jax.random.key(0)))
    ts = []
    for i in range(n):
        t = time.perf_counter()
        jax.block_until_ready(jaxvpt.render(scene, key=jax.random.key(i + 1)))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--renders", type=int, default=24)
    ap.add_argument("--out", default=str(HERE / "results"))
    a = ap.parse_args(argv)
    rows = []
    for name in ("nofog", "cornell_fog", "thin", "dense"):
        path = ROOT / "scenes" / f"{name}.toml"
        speed = {
            s: 1.0 / seconds(jaxvpt.load_scene(path, width=128, height=128, spp=64, max_depth=8, sampler=s))
            for s in ("independent", "stratified")
        }
        for spp in (16, 64):
            var = {}
            for s in ("independent", "stratified"):
                sc = jaxvpt.load_scene(path, width=a.size, height=a.size, spp=spp, max_depth=8, sampler=s)
                imgs = np.array([np.asarray(jaxvpt.render(sc, key=jax.random.key(100 + i))) for i in range(a.renders)])
                var[s] = float(imgs.var(0, ddof=1).mean())
            vr = var["independent"] / var["stratified"]
            sr = speed["stratified"] / speed["independent"]
            rows.append(dict(scene=name, spp=spp, variance_ratio=vr, speed_ratio=sr, efficiency_ratio=vr * sr))
            print(rows[-1], flush=True)
    data = dict(
        command="python experiments/sampler_variance.py " + " ".join(argv or sys.argv[1:]),
        commit=head_commit(),
        device=str(jax.devices()[0]),
        machine=platform.machine(),
        jax=jax.__version__,
        size=a.size,
        renders=a.renders,
        rows=rows,
    )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    text = report(data)
    (out / "sampler_variance.md").write_text(text)
    (out / "sampler_variance.json").write_text(json.dumps(data, indent=2) + "\n")
    print(text)


def report(d) -> str:
    rows = d["rows"]
    lines = [
        "# Does the stratified sampler pay for itself?",
        "",
        f"Pixel variance at equal spp ({d['size']}x{d['size']}, max_depth 8, {d['renders']} renders per "
        "variance, mean over pixels and channels) and speed (128x128, 64 spp, median of 3) of "
        '`sampler = "stratified"` against `"independent"`.',
        "",
        f"Command: `{d['command'].strip()}`; commit {d['commit']}; {d['machine']}, {d['device']}, jax {d['jax']}.",
        "",
        "| scene | spp | variance ratio (independent / stratified) | speed ratio (stratified / independent) | "
        "efficiency ratio |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['scene']} | {r['spp']} | {r['variance_ratio']:.2f} | {r['speed_ratio']:.2f} | "
        f"{r['efficiency_ratio']:.2f} |"
        for r in rows
    ]
    loses = [f"{r['scene']} at {r['spp']} spp" for r in rows if r["efficiency_ratio"] <= 1]
    best = max(rows, key=lambda r: r["efficiency_ratio"])
    lines += [
        "",
        "Conclusion: stratification is more efficient in every row"
        + (f" but {', '.join(loses)}" if loses else "")
        + f"; the largest gain is {best['efficiency_ratio']:.1f}x ({best['scene']}, {best['spp']} spp).",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
