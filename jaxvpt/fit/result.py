"""``FitResult``: fitted coefficients, their errors and the history of the fit."""

from __future__ import annotations

import dataclasses
from typing import Optional


@dataclasses.dataclass
class FitResult:
    """Fitted coefficients with their uncertainty and the history of the fit.

    ``values``, ``stderr``, ``mc_stderr``, ``total_stderr``: scene units, one
    entry per fitted coefficient.  ``total_stderr`` is the error to quote: for
    ``gn`` the Monte Carlo error of the averaged estimate (``mc_stderr``, from
    the spread of the iterates) combined with the target's own noise and any
    model mismatch (a sandwich covariance of the averaged residual,
    :func:`jaxvpt.fit.uncertainty.target_covariance`); for the fixed-key
    baselines the Gauss-Newton covariance ``stderr``.  ``correlation``: p x p in
    ``params`` order.  ``renders``: images rendered (each with its derivative
    images); ``pairs``: render pairs per iteration at the end, ``pairs_history``
    per iteration; ``step_sd``: the standard deviation of one step at the final
    pair count, in log sigma_t and log albedo (where the solver measures it); ``averaged``: iterates in the final averaging window.
    ``result``: "successful" when the tolerance was met.
    ``value_history``: the iterates; ``estimate_history``: the estimate after
    each iteration (``gn``: the window's mean once averaging has begun);
    ``time_history``: seconds since the fit started.  ``timings``: where the
    time went, in seconds (``trace``, ``lower``, ``compile``, ``cache_load``,
    ``solve``, ``total``).
    """

    params: tuple
    values: dict
    stderr: dict
    total_stderr: dict
    correlation: list
    iterations: int
    renders: int
    result: str
    solver: str
    spp: int
    max_depth: int
    estimator: str
    width: int
    height: int
    timings: dict
    loss_history: list = dataclasses.field(default_factory=list)
    value_history: list = dataclasses.field(default_factory=list)
    estimate_history: list = dataclasses.field(default_factory=list)
    time_history: list = dataclasses.field(default_factory=list)
    mc_stderr: Optional[dict] = None
    pairs: int = 1
    pairs_history: list = dataclasses.field(default_factory=list)
    step_sd: Optional[dict] = None
    averaged: int = 0
    interrupted: bool = False
    warnings: list = dataclasses.field(default_factory=list)

    @property
    def success(self) -> bool:
        return self.result == "successful" and not self.interrupted

    @property
    def wall_s(self) -> float:
        """Seconds of the whole fit, compilation included."""
        return self.timings["total"]

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"success": self.success}

    def table(self) -> str:
        rows = [f"{'param':<8} {'value':>12} {'error':>11} {'rel':>7} {'GN stderr':>11}"
                + ("  MC error" if self.mc_stderr else "")]
        for p in self.params:
            v, e = self.values[p], self.total_stderr[p]
            rel = "" if p == "g" else f"{e / abs(v):7.2%}" if v else "    inf"  # (g: the error is absolute)
            line = f"{p:<8} {v:12.5g} {e:11.3g} {rel:>7} {self.stderr[p]:11.3g}"
            if self.mc_stderr:
                line += f"  {self.mc_stderr[p]:8.3g}"
            rows.append(line)
        if len(self.params) == 2:
            rows.append(f"correlation {self.correlation[0][1]:+.3f}")
        elif len(self.params) > 2:
            rows.append("correlation " + ", ".join(
                f"{self.params[i]}/{self.params[j]} {self.correlation[i][j]:+.3f}"
                for i in range(len(self.params)) for j in range(i + 1, len(self.params))))
        t = self.timings
        rows.append(
            f"{self.solver}: {self.iterations} iterations, {self.renders} renders"
            + (f" (up to {self.pairs} pairs per iteration)" if self.pairs > 1 else "")
            + f", {t['total']:.2f} s (solve {t['solve']:.2f} s, compile {t['compile']:.2f} s, "
            f"trace {t['trace'] + t['lower']:.2f} s), {self.result}" + (", interrupted" if self.interrupted else "")
        )
        rows += [f"warning: {w}" for w in self.warnings]
        return "\n".join(rows)
