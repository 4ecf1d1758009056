"""Where the test suite's time goes: XLA compilations per test.

As a pytest plugin it records every compilation JAX reports (tracing, backend compile,
compilation-cache hits) with the test that caused it, one JSON file per xdist worker::

    PYTHONPATH=experiments python -m pytest -q -p suite_compiles --durations=0 > suite.log

Then ``python experiments/suite_compiles.py`` prints the totals and the tests that
compile the most (``--top``).  Tests that run in subprocesses (the CLI, devices,
processes, the notebook) are not seen.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os

OUT = os.environ.get("SUITE_COMPILES_OUT", "suite_compiles")  # file prefix
_rows: list = []
_current: list = [None]


def _listener(event, duration, **kw):
    name = event.rsplit("/", 1)[-1]
    if name in ("backend_compile_duration", "jaxpr_trace_duration", "compile_time_saved_sec"):
        _rows.append((_current[0], name, kw.get("fun_name", ""), duration))


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listener)


def pytest_runtest_logstart(nodeid, location):
    _current[0] = nodeid


def pytest_runtest_logfinish(nodeid, location):
    _current[0] = None


def pytest_sessionfinish(session):
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(f"{OUT}.{worker}.json", "w") as f:
        json.dump(_rows, f)


def report(prefix: str, top: int) -> None:
    rows = [r for f in sorted(glob.glob(f"{prefix}.*.json")) for r in json.load(open(f))]
    total = collections.Counter()
    count = collections.Counter()
    per_test = collections.defaultdict(lambda: collections.Counter())
    for test, kind, _, seconds in rows:
        total[kind] += seconds
        count[kind] += 1
        per_test[(test or "(outside a test)").split("[")[0]][kind] += seconds
    print("| event | count | seconds |\n|---|---|---|")
    for kind in ("backend_compile_duration", "jaxpr_trace_duration", "compile_time_saved_sec"):
        print(f"| {kind} | {count[kind]} | {total[kind]:.1f} |")
    print("\n| test (all parameters) | backend compile s | tracing s |\n|---|---|---|")
    ranked = sorted(per_test.items(), key=lambda kv: -kv[1]["backend_compile_duration"])
    for test, c in ranked[:top]:
        print(f"| {test} | {c['backend_compile_duration']:.1f} | {c['jaxpr_trace_duration']:.1f} |")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--prefix", default=OUT, help="the JSON files' prefix (default: %(default)s)")
    ap.add_argument("--top", type=int, default=25, help="tests to list (default: %(default)s)")
    a = ap.parse_args()
    report(a.prefix, a.top)
