"""Where a program's time goes: tracing, lowering, XLA compilation, cache loads.

JAX reports the duration of each phase through ``jax.monitoring``; a
:class:`CompileTimer` sums them while it is open, so a fit or a render can
report its compile and trace time apart from its run time without changing
how anything is compiled.
"""

from __future__ import annotations

import contextlib
import threading
import time

_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",  # includes a cache load
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load",
}
_active: list = []
_lock = threading.Lock()
_registered = False


def _listener(event: str, duration: float, **_) -> None:
    name = _EVENTS.get(event)
    if name is None:
        return
    with _lock:
        for timer in _active:
            timer.totals[name] += duration


class CompileTimer:
    """Context manager summing JAX's trace / lower / compile / cache-load seconds.

    ``compile`` excludes cache loads (reported as ``cache_load``); ``run`` is
    the rest of the wall time inside the block.
    """

    def __init__(self):
        self.totals = {k: 0.0 for k in ("trace", "lower", "compile", "cache_load")}
        self.wall = 0.0

    def __enter__(self):
        global _registered
        if not _registered:
            import jax.monitoring

            jax.monitoring.register_event_duration_secs_listener(_listener)
            _registered = True
        self._t0 = time.perf_counter()
        with _lock:
            _active.append(self)
        return self

    def __exit__(self, *exc):
        with _lock:
            _active.remove(self)
        self.wall = time.perf_counter() - self._t0
        return False

    @contextlib.contextmanager
    def paused(self):
        """A block whose phases are not counted (its caller measures them itself)."""
        with _lock:
            _active.remove(self)
        try:
            yield
        finally:
            with _lock:
                _active.append(self)

    def report(self) -> dict:
        """Seconds by phase: trace, lower, compile (XLA, without cache loads),
        cache_load, and run (the rest of the wall time)."""
        t = dict(self.totals)
        t["compile"] = max(t["compile"] - t["cache_load"], 0.0)
        wall = self.wall if self.wall else time.perf_counter() - self._t0
        t["run"] = max(wall - sum(t.values()), 0.0)
        return t
