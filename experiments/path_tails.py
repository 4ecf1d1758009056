"""How heavy-tailed are one path's contributions?  (Why dense fog's error bars are hard.)

    python experiments/path_tails.py                      # cornell_fog and dense, 32x32 (about 20 s)
    python experiments/path_tails.py --specs dense:32:freeflight+equiangular --renders 1024

For each ``SCENE:SIZE[:ESTIMATOR]`` (max_depth 24): ``--renders`` one-path-per-pixel
images with independent keys.  Each path's value (its RGB sum) is divided by
its pixel's mean over the renders; over all these ratios it reports:

* the Hill estimate of the tail index from the largest ``k`` (a fraction of
  all paths): below 2 the variance is carried by rare paths, so a pixel's
  variance estimated from one image (or a few) is usually too small;
* the share of the image carried by the largest 0.01% and 0.1% of paths.

Prints a markdown table and writes ``--out/path_tails.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from provenance import head_commit  # noqa: E402

import jaxvpt  # noqa: E402

FRACTIONS = (2e-4, 6e-4, 2e-3, 6e-3)  # the top k of all paths the Hill estimates use


def hill(x_desc: np.ndarray, k: int) -> float:
    """Hill's estimate of the tail index from the ``k`` largest of ``x_desc`` (sorted, descending)."""
    m = float(np.mean(np.log(x_desc[:k] / x_desc[k])))
    return float("inf") if m == 0 else 1.0 / m  # (the k largest all equal: no tail to measure)


def tails(values: np.ndarray) -> dict:
    """``values`` ``(renders, h, w)``: one path per pixel per render."""
    mean = values.mean(0)
    x = np.sort((values / np.where(mean > 0, mean, np.inf)).ravel())[::-1]
    n = x.size
    return dict(
        paths=int(n),
        tail_index={f"{f:g}": hill(x, max(int(f * n), 10)) for f in FRACTIONS},
        top_share={f"{f:g}": float(x[: max(int(f * n), 1)].sum() / x.sum()) for f in (1e-4, 1e-3)},
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--specs", nargs="+", default=["cornell_fog:32", "dense:32", "dense:32:freeflight+equiangular"])
    p.add_argument("--renders", type=int, default=512)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    rows = []
    for spec in a.specs:
        name, size, *est = spec.split(":")
        scene = jaxvpt.load_scene(
            HERE.parent / "scenes" / f"{name}.toml", width=int(size), height=int(size), max_depth=24
        )
        estimator = est[0] if est else scene.estimator
        one = jax.jit(lambda k: jaxvpt.render(scene, key=k, spp=1, estimator=estimator))  # noqa: B023
        values = np.stack([np.asarray(one(jax.random.key(i))).sum(-1) for i in range(a.renders)])
        rows.append(dict(scene=name, size=int(size), estimator=estimator, renders=a.renders, **tails(values)))
        print(rows[-1], flush=True)
    data = dict(
        config=vars(a) | {"out": str(a.out)},
        rows=rows,
        commit=head_commit(),
        command="python experiments/path_tails.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    )
    text = report(data)
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "path_tails.json").write_text(json.dumps(data, indent=1, default=str) + "\n")
    (a.out / "path_tails.md").write_text(text)


def report(d: dict) -> str:
    lines = [
        "# How heavy-tailed is one path's contribution?",
        "",
        f"One path per pixel, {d['rows'][0]['renders']} renders per scene at max_depth 24; each path's value "
        "over its pixel's mean. A tail index below 2 means the variance is carried by rare paths.",
        "",
        f"Command: `{d['command'].strip()}`; commit {d['commit']}.",
        "",
        "| scene | size | estimator | tail index, top "
        + " / ".join(f"{f:.2%}" for f in FRACTIONS)
        + " | share of the top 0.01% / 0.1% |",
        "|---|---|---|---|---|",
    ]
    heavy = []
    for r in d["rows"]:
        lines.append(
            f"| {r['scene']} | {r['size']} | {r['estimator']} | "
            + " / ".join(f"{v:.2f}" for v in r["tail_index"].values())
            + " | "
            + " / ".join(f"{v:.1%}" for v in r["top_share"].values())
            + " |"
        )
        if min(r["tail_index"].values()) < 2:
            heavy.append(f"{r['scene']} ({r['estimator']})")
    lines += [
        "",
        "Conclusion: "
        + (
            f"the tail index falls below 2 in {', '.join(heavy)}: there a pixel's variance "
            "estimated from a few renders is usually too small."
            if heavy
            else "every tail index is 2 or more: the variance is finite and estimable from a few renders."
        ),
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
