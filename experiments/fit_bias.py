"""Is the default fit unbiased, and are its error bars right?  Many keys, one target (or one per key).

    python experiments/fit_bias.py                 # 16x16, max_depth 8, 8 keys, 64 iterations (~3 min on 2 cores)

The target is rendered at ``--target-spp`` with the fit's own max_depth (so
depth truncation cannot bias anything); with ``--target-per-key`` every key
gets its own independent target, so that the target's noise is part of the
spread rather than a shift shared by every fit (the sound test; one shared
target is the default for speed).  Then ``jaxvpt.fit`` (solver ``gn``)
starts at the truth with ``--keys`` different keys.  Printed: each fit's
relative error with its Monte Carlo error and GN standard error, then the
mean error over keys with its standard error (an unbiased fit gives a mean
within about 2 of them of 0) and the spread of the errors next to the mean
reported ``total_stderr`` (calibrated error bars: about equal; the RMS of
error / total_stderr near 1).
With ``--reference-spp N`` a reference image is rendered too (in 16384-spp
chunks, keys no target uses), and each fit's error is split into the linear
response to its target's noise, ``A^-1 J^T W (target - reference)`` with the
fit's own whitened Jacobian ``J`` and weights ``W`` at the end, and the rest,
its Monte Carlo error: printed are the response per key, ``(error - response) /
mc_stderr`` (calibrated Monte Carlo error bars: RMS near 1), the spread of the
responses next to the target's part of ``total_stderr``, and the correlation
of errors and responses.  (The reference's own noise shifts every response
alike by ``target_spp / N`` of the target's variance.)
Writes ``--out/fit_bias.json`` (other scenes: ``fit_bias_SCENE.json``; other
sizes than 16: ``..._SIZE.json``).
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
F = importlib.import_module("jaxvpt.fit")  # (the module; jaxvpt.fit is the function)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="cornell_fog")
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--spp", type=int, default=None, help="fit spp (default: jaxvpt.fit's)")
    p.add_argument("--target-spp", type=int, default=16384)
    p.add_argument("--keys", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=64)
    p.add_argument("--target-per-key", action="store_true",
                   help="render an independent target for every key (then the target's own noise is part of "
                        "the spread, not a bias shared by every key)")
    p.add_argument("--reference-spp", type=int, default=0,
                   help="render a reference at this spp and split each error into the target's part and the MC part")
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    scene = jaxvpt.load_scene(HERE.parent / "scenes" / f"{a.scene}.toml", width=a.size, height=a.size,
                              max_depth=a.max_depth)
    truth = {"sigma_s": float(scene.medium.sigma_s), "sigma_t": float(scene.medium.sigma_t)}
    def make_target(k):
        return np.asarray(jaxvpt.render(scene, key=jax.random.key(2024 + k), spp=a.target_spp))

    ref = None
    if a.reference_spp:
        chunk = min(a.reference_spp, 16384)
        ref = np.mean([np.asarray(jaxvpt.render(scene, key=jax.random.key(900000 + i), spp=chunk), np.float64)
                       for i in range(max(a.reference_spp // chunk, 1))], 0)
        # the fit's whitened Jacobian and whitening at its end: the arguments of its sandwich
        seen = {}
        sandwich = F._target_covariance

        def spy(J, r, L, cov_render, renders):
            seen.update(J=J, L=L)
            return sandwich(J, r, L, cov_render, renders)
        F._target_covariance = spy
    target = make_target(0)
    rows = []
    for k in range(a.keys):
        if a.target_per_key and k:
            target = make_target(k)
        r = jaxvpt.fit(scene, target, init=truth, spp=a.spp, max_depth=a.max_depth, max_steps=a.max_steps,
                       tol=0.0, key=jax.random.key(100 + k))
        row = {q: dict(err=r.values[q] / truth[q] - 1, mc=r.mc_stderr[q] / truth[q], gn=r.stderr[q] / truth[q],
                       total=r.total_stderr[q] / truth[q])
               for q in r.params}
        if ref is not None:
            J, L = seen["J"], seen["L"]
            A = np.einsum("jhwc,khwc->jk", J, J)
            shift = np.linalg.solve(A, np.einsum("jhwc,hwc->j", J, F.whiten(L, target - ref)))
            for q, d in zip(r.params, shift):
                row[q]["response"] = float(d) / truth[q]
                row[q]["z_mc"] = (row[q]["err"] - row[q]["response"]) / row[q]["mc"]
        rows.append(row)
        print(f"key {k}: " + "  ".join(f"{q} {v['err']:+.2%} (total {v['total']:.2%}; MC {v['mc']:.2%}, "
                                      f"GN {v['gn']:.2%})"
                                      + (f" response {v['response']:+.2%}, z_mc {v['z_mc']:+.2f}"
                                         if "response" in v else "")
                                      for q, v in row.items()), flush=True)
    summary = {}
    for q in truth:
        e = np.array([r[q]["err"] for r in rows])
        bars = np.array([r[q]["total"] for r in rows])
        hyp = np.array([np.hypot(r[q]["mc"], r[q]["gn"]) for r in rows])
        summary[q] = dict(mean_err=float(e.mean()), se_mean=float(e.std(ddof=1) / np.sqrt(len(e))),
                          spread=float(e.std(ddof=1)), mean_reported=float(bars.mean()),
                          mean_hypot=float(hyp.mean()), z_rms=float(np.sqrt(np.mean((e / bars) ** 2))))
        if ref is not None:
            resp = np.array([r[q]["response"] for r in rows])
            z = np.array([r[q]["z_mc"] for r in rows])
            part = np.sqrt(np.maximum(bars**2 - np.array([r[q]["mc"] for r in rows]) ** 2, 0.0))
            summary[q].update(z_mc_rms=float(np.sqrt(np.mean(z**2))), z_mc_mean=float(z.mean()),
                              response_rms=float(np.sqrt(np.mean(resp**2))),
                              mean_target_part=float(part.mean()),
                              corr_err_response=float(np.corrcoef(e, resp)[0, 1]) if len(e) > 2 else None)
        s = summary[q]
        if ref is not None:
            print(f"{q}: (error - response) / mc_stderr: RMS {s['z_mc_rms']:.2f}, mean {s['z_mc_mean']:+.2f}; "
                  f"RMS response {s['response_rms']:.2%} against a mean target part of total_stderr "
                  f"{s['mean_target_part']:.2%}; corr(error, response) {s['corr_err_response']}")
        print(f"{q}: mean error {s['mean_err']:+.2%} +- {s['se_mean']:.2%} over {len(e)} keys; spread "
              f"{s['spread']:.2%} against a mean reported total_stderr of {s['mean_reported']:.2%} "
              f"(hypot(stderr, mc_stderr) {s['mean_hypot']:.2%}); RMS of error / total_stderr {s['z_rms']:.2f}")
    a.out.mkdir(parents=True, exist_ok=True)
    name = "fit_bias" + ("" if a.scene == "cornell_fog" else f"_{a.scene}") + ("" if a.size == 16 else f"_{a.size}")
    name += ".json"
    (a.out / name).write_text(json.dumps(dict(config={k: str(v) for k, v in vars(a).items()},
                                                         fits=rows, summary=summary), indent=2) + "\n")


if __name__ == "__main__":
    main()
