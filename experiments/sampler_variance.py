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
import statistics
import time
from pathlib import Path

import jax
import numpy as np

import jaxvpt

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent


def seconds(scene, n=3):
    jax.block_until_ready(jaxvpt.render(scene, key=jax.random.key(0)))
    ts = []
    for i in range(n):
        t = time.perf_counter()
        jax.block_until_ready(jaxvpt.render(scene, key=jax.random.key(i + 1)))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--renders", type=int, default=24)
    ap.add_argument("--out", default=str(HERE / "results"))
    a = ap.parse_args()
    rows = []
    lines = [f"Stratified vs independent sampler, max_depth 8, {a.size}x{a.size}, {a.renders} renders per variance; "
             f"speed at 128x128, 64 spp ({jax.devices()[0]}):", "",
             "| scene | spp | variance ratio (independent / stratified) | speed ratio (stratified / independent) | "
             "efficiency ratio |", "|---|---|---|---|---|"]
    for name in ("nofog", "cornell_fog", "thin", "dense"):
        path = ROOT / "scenes" / f"{name}.toml"
        speed = {s: 1.0 / seconds(jaxvpt.load_scene(path, width=128, height=128, spp=64, max_depth=8, sampler=s))
                 for s in ("independent", "stratified")}
        for spp in (16, 64):
            var = {}
            for s in ("independent", "stratified"):
                sc = jaxvpt.load_scene(path, width=a.size, height=a.size, spp=spp, max_depth=8, sampler=s)
                imgs = np.array([np.asarray(jaxvpt.render(sc, key=jax.random.key(100 + i))) for i in range(a.renders)])
                var[s] = float(imgs.var(0, ddof=1).mean())
            vr = var["independent"] / var["stratified"]
            sr = speed["stratified"] / speed["independent"]
            rows.append(dict(scene=name, spp=spp, variance_ratio=vr, speed_ratio=sr, efficiency_ratio=vr * sr))
            lines.append(f"| {name} | {spp} | {vr:.2f} | {sr:.2f} | {vr * sr:.2f} |")
            print(lines[-1], flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sampler_variance.md").write_text("\n".join(lines) + "\n")
    (out / "sampler_variance.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
