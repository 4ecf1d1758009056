"""How noisy is one gn iteration, and how many render pairs does gn average per iteration?

    python experiments/step_noise.py                     # cornell_fog 16/32/64, dense 16/32, white 32 (about 5 minutes)
    python experiments/step_noise.py --specs dense:16 cornell_fog:64

For each ``SCENE:SIZE``: a 4096-spp target, then ``--keys`` gn fits from the
truth (the fit's default spp, max_depth 24), first held to one render pair
per iteration (``GN_MAX_PAIRS = 1``: the measured ``step_sd`` of one pair's
step, in log sigma_t and log albedo: ``NOISE_NAMES``), then with gn's own choice
(``pairs``, see ``jaxvpt.fit.GN_STEP_NOISE``).  Prints a markdown table and
writes ``--out/step_noise.json``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import jaxvpt  # noqa: E402

F = importlib.import_module("jaxvpt.fit")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--specs", nargs="+", default=["cornell_fog:16", "cornell_fog:32", "cornell_fog:64",
                                                   "dense:16", "dense:32", "white:32"])
    p.add_argument("--keys", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    rows = []
    print(f"| scene | size | spp | one pair's step sd (log sigma_t / log albedo) | gn's pairs | "
          f"threshold {F.GN_STEP_NOISE[0]} / {F.GN_STEP_NOISE[1]} |")
    print("|---|---|---|---|---|---|")
    for spec in a.specs:
        name, size = spec.split(":")
        scene = jaxvpt.load_scene(HERE.parent / "scenes" / f"{name}.toml", width=int(size), height=int(size),
                                  max_depth=24)
        truth = {"sigma_s": float(scene.medium.sigma_s), "sigma_t": float(scene.medium.sigma_t)}
        target = np.asarray(jaxvpt.render(scene, key=jax.random.key(2024), spp=4096))
        for k in range(a.keys):
            kw = dict(init=truth, max_depth=24, max_steps=a.max_steps, tol=0.0, key=jax.random.key(100 + k))
            cap = F.GN_MAX_PAIRS
            F.GN_MAX_PAIRS = 1
            try:
                one = F.fit(scene, target, **kw)
            finally:
                F.GN_MAX_PAIRS = cap
            own = F.fit(scene, target, **kw)
            sd = [one.step_sd[c] for c in F.NOISE_NAMES]
            row = dict(scene=name, size=int(size), spp=one.spp, key=100 + k, step_sd=sd, pairs=own.pairs,
                       err_one={q: one.values[q] / truth[q] - 1 for q in one.params},
                       err_own={q: own.values[q] / truth[q] - 1 for q in own.params})
            rows.append(row)
            print(f"| {name} | {size} | {one.spp} | {sd[0]:.3f} / {sd[1]:.3f} | {own.pairs} | |", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "step_noise.json").write_text(json.dumps(dict(config=vars(a) | {"out": str(a.out)}, rows=rows),
                                                      indent=1, default=str))


if __name__ == "__main__":
    main()
