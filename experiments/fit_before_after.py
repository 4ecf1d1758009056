"""Is the default fit as fast as before a change?  Cold and warm ``jaxvpt fit``, old tree against this one.

    python experiments/fit_before_after.py --before 766f191 --repeats 2

Checks the commit ``--before`` out into a temporary worktree and runs the
README's fit (``jaxvpt fit`` of the 64x64 cornell_fog target from a start
about 2x and 3x off, default settings) in fresh processes, each tree with its
own empty compilation cache (cold) and then again (warm), the two trees
interleaved ``--repeats`` times so that a slow spell of the machine hits both.
Prints wall seconds from process start, iterations and the reported errors;
writes ``--out/fit_before_after.{json,md}`` with the ratios after / before of
the median walls.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
from bench import FIT_START, fit_target, timed_command  # noqa: E402
from provenance import head_commit  # noqa: E402


def fit_once(tree: Path, target: Path, cache: Path, out: Path) -> dict:
    env = {**os.environ, "JAXVPT_CACHE_DIR": str(cache), "PYTHONPATH": str(tree)}
    cmd = [
        sys.executable,
        "-m",
        "jaxvpt.cli",
        "fit",
        str(target),
        "--scene",
        str(ROOT / "scenes" / "cornell_fog.toml"),
        "--init",
        FIT_START,
        "--json",
        str(out),
        "--no-progress",
    ]
    wall, rss, _ = timed_command(cmd, env, cwd=tree)  # (in the tree: ``-m`` would import the caller's directory)
    r = json.loads(out.read_text())
    return dict(
        wall_s=wall,
        peak_rss_mb=rss,
        iterations=r["iterations"],
        result=r["result"],
        err={p: r["values"][p] / t - 1 for p, t in (("sigma_s", 0.8e-3), ("sigma_t", 1e-3))},
        reported={p: r["total_stderr"][p] / r["values"][p] for p in ("sigma_s", "sigma_t")},
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--before", required=True, help="the commit to compare with")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    import jaxvpt
    from jaxvpt import io

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = tmp / "before"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(old), a.before], cwd=ROOT, check=True, capture_output=True
        )
        try:
            target = tmp / "target.exr"
            io.write_exr(target, fit_target(jaxvpt.load_scene("cornell_fog", width=64, height=64), 64))
            for rep in range(a.repeats):
                for name, tree in (("before", old), ("after", ROOT)):
                    cache = tmp / f"cache_{name}_{rep}"
                    for state in ("cold", "warm"):
                        r = dict(fit_once(tree, target, cache, tmp / "fit.json"), tree=name, cache=state, repeat=rep)
                        rows.append(r)
                        print(
                            f"{name} {state}: {r['wall_s']:.1f} s, {r['iterations']} iterations, errors "
                            f"{r['err']['sigma_s']:+.2%} / {r['err']['sigma_t']:+.2%}",
                            flush=True,
                        )
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, capture_output=True)
    med = {
        (t, c): float(np.median([r["wall_s"] for r in rows if r["tree"] == t and r["cache"] == c]))
        for t in ("before", "after")
        for c in ("cold", "warm")
    }
    ratio = {c: med[("after", c)] / med[("before", c)] for c in ("cold", "warm")}
    doc = dict(
        before=a.before,
        after=head_commit(),
        rows=rows,
        ratio=ratio,
        command="python experiments/fit_before_after.py " + " ".join(sys.argv[1:] if argv is None else argv),
    )
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fit_before_after.json").write_text(json.dumps(doc, indent=2) + "\n")
    (a.out / "fit_before_after.md").write_text(markdown(doc, med))
    print(f"after / before, median wall: cold {ratio['cold']:.2f}, warm {ratio['warm']:.2f}")


def markdown(doc, med) -> str:
    lines = [
        "# Is the default fit as fast as before?",
        "",
        f"`jaxvpt fit` of the 64x64 cornell_fog target from `--init {FIT_START}`, default settings, in fresh "
        f"processes: commit {doc['before']} (before) against {doc['after']} (after), interleaved, each with its own "
        "empty compilation cache (cold) and then again (warm).",
        "",
        f"Command: `{doc['command']}`.",
        "",
        "| tree | cache | repeat | wall s | iterations | error sigma_s / sigma_t | reported error |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['tree']} | {r['cache']} | {r['repeat']} | {r['wall_s']:.1f} | {r['iterations']} | "
            f"{r['err']['sigma_s']:+.2%} / {r['err']['sigma_t']:+.2%} | "
            f"{r['reported']['sigma_s']:.2%} / {r['reported']['sigma_t']:.2%} |"
        )
    lines += [
        "",
        f"Median wall: cold {med[('before', 'cold')]:.1f} s before, {med[('after', 'cold')]:.1f} s after "
        f"(ratio {doc['ratio']['cold']:.2f}); warm {med[('before', 'warm')]:.1f} s before, "
        f"{med[('after', 'warm')]:.1f} s after (ratio {doc['ratio']['warm']:.2f}).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
