"""Where a study's numbers come from: the commit that measured them."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def head_commit() -> str:
    """The checked-out commit (short hash), ``unknown`` outside a git checkout."""
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def stored_commit(results: dict, path: Path) -> str:
    """The commit recorded in ``results``, else the commit that last stored ``path``
    (results measured before studies recorded their commit)."""
    if results.get("commit"):
        return results["commit"]
    out = subprocess.run(["git", "log", "-1", "--format=%h", "--", str(path)], cwd=ROOT, capture_output=True, text=True)
    return (out.stdout.strip() + " (the commit that stored the results)") if out.stdout.strip() else "unknown"
