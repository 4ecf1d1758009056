"""Fingerprints of the renderer's and the fit's outputs, to check that a refactor changes
no program: one hash per image (every estimator and medium kind, the walks, the one-pass
derivatives, depth images, progressive rendering) and of a short fit's iterates.

    python experiments/fingerprint.py --out before.json
    python experiments/fingerprint.py --compare before.json

Two runs on the same machine and JAX give the same hashes where the programs are the same.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import jax
import numpy as np

import jaxvpt

SCENES = Path(__file__).resolve().parent.parent / "scenes"
ESTIMATORS = ("seed", "freeflight", "transmittance-branch", "equiangular", "freeflight+equiangular")


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()[:16]


def load(name, **kw):
    return jaxvpt.load_scene(SCENES / f"{name}.toml", width=16, height=12, spp=4, max_depth=4, **kw)


def render_depths():
    if hasattr(jaxvpt, "render_depths"):
        return jaxvpt.render_depths
    import importlib

    return importlib.import_module("jaxvpt.depths").render_depths


def fingerprints() -> dict:
    key = jax.random.key(3)
    out = {}
    out["nofog"] = digest(jaxvpt.render(load("nofog"), key=key))
    for name in ("cornell_fog", "droplet_fog", "haze_rgb", "height_fog"):
        for est in ESTIMATORS:
            out[f"{name}/{est}"] = digest(*jaxvpt.render_stats(load(name, estimator=est), key=key)[:2])
        d = jaxvpt.render_derivatives(load(name, estimator="freeflight+equiangular"), key=key)
        out[f"{name}/derivatives"] = digest(*[x for x in d if x is not None])
    base = load("cornell_fog")
    for label, kw in (
        ("rr", dict(rr_depth=2)),
        ("thin", dict(thin_depth=2)),
        ("stratified", dict(sampler="stratified")),
        ("power", dict(mis="power", estimator="freeflight+equiangular")),
    ):
        out[f"cornell_fog/{label}"] = digest(jaxvpt.render(base.replace(**kw), key=key))
    thin = base.replace(thin_depth=2, estimator="freeflight+equiangular")
    out["cornell_fog/thin/derivatives"] = digest(
        *[x for x in jaxvpt.render_derivatives(thin, key=key) if x is not None]
    )
    out["cornell_fog/rr/derivatives"] = digest(
        *[x for x in jaxvpt.render_derivatives(base.replace(rr_depth=2), key=key) if x is not None]
    )
    out["cornell_fog/depths"] = digest(*render_depths()(base, key=key))
    p = jaxvpt.render_progressive(base.replace(chunk=64), key=key, progress=False)
    out["cornell_fog/progressive"] = digest(p.mean, p.stderr)
    grad = jax.grad(lambda s: jaxvpt.render(s, key=key).sum())(base)
    out["cornell_fog/grad"] = digest(grad.medium.sigma_s, grad.medium.sigma_t)
    target = np.asarray(jaxvpt.render(base, key=jax.random.key(9), spp=64, max_depth=6))
    res = jaxvpt.fit(
        base,
        target,
        init={"sigma_s": 1.6e-3, "sigma_t": 2e-3},
        config=jaxvpt.FitConfig(spp=4, max_depth=6),
        key=jax.random.key(1),
        max_steps=12,
        progress=False,
    )
    out["fit/iterates"] = hashlib.sha256(json.dumps([res.value_history, res.estimate_history]).encode()).hexdigest()[
        :16
    ]
    out["fit/values"] = json.dumps({k: res.values[k] for k in res.params})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the fingerprints here (JSON)")
    ap.add_argument("--compare", help="compare with fingerprints written before")
    a = ap.parse_args(argv)
    fp = fingerprints()
    if a.out:
        Path(a.out).write_text(json.dumps(fp, indent=1))
    if not a.compare:
        for k, v in fp.items():
            print(f"{k:40s} {v}")
        return 0
    old = json.loads(Path(a.compare).read_text())
    bad = [k for k in sorted(set(old) | set(fp)) if old.get(k) != fp.get(k)]
    for k in sorted(set(old) | set(fp)):
        print(f"{k:40s} {'same' if k not in bad else 'DIFFERENT'}")
    print(f"{len(fp) - len(bad)} of {len(set(old) | set(fp))} the same")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
