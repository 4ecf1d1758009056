"""``FitResult``: fitted coefficients, their errors and the history of the fit."""

from __future__ import annotations

import dataclasses
from typing import Optional


@dataclasses.dataclass
class FitResult:
    """Fitted coefficients with their uncertainty and the history of the fit.

    ``values``, ``stderr``, ``mc_stderr``, ``total_stderr``: scene units, one
    entry per fitted value (a list ``[r, g, b]`` for a chromatic medium's
    coefficient).  ``total_stderr`` is the error to quote: for
    ``gn`` the Monte Carlo error of the averaged estimate (``mc_stderr``, from
    the spread of the iterates) combined with the target's own noise and any
    model mismatch (a sandwich covariance of the averaged residual,
    :func:`jaxvpt.fitting.solver.uncertainty.target_covariance`); for the fixed-key
    baselines the Gauss-Newton covariance ``stderr``.  ``correlation``: p x p in
    ``params`` order.  ``renders``: images rendered (each with its derivative
    images); ``labels``: the names of ``correlation``'s rows (``sigma_t[r]`` ... for a
    chromatic coefficient); ``pairs``: render pairs per iteration at the end, ``pairs_history``
    per iteration; ``step_sd``: the standard deviation of one step at the final
    pair count, in log sigma_t and log albedo (where the solver measures it); ``gain``: the
    fraction of each Gauss-Newton step taken at the end (below 1 where the steps were noisy); ``averaged``:
    iterates in the final averaging window.  ``misfit``: how much of the whitened residual varies
    smoothly over the image rather than from pixel to pixel (:mod:`.goodness`; about 1, within
    ``misfit_sd``, where the model explains the target; larger where it does not, with a warning).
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
    labels: list = dataclasses.field(default_factory=list)
    loss_history: list = dataclasses.field(default_factory=list)
    value_history: list = dataclasses.field(default_factory=list)
    estimate_history: list = dataclasses.field(default_factory=list)
    time_history: list = dataclasses.field(default_factory=list)
    mc_stderr: Optional[dict] = None
    pairs: int = 1
    pairs_history: list = dataclasses.field(default_factory=list)
    step_sd: Optional[dict] = None
    gain: float = 1.0
    averaged: int = 0
    interrupted: bool = False
    warnings: list = dataclasses.field(default_factory=list)
    misfit: Optional[float] = None
    misfit_sd: Optional[float] = None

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
        rows = [f"{'param':<11} {'value':>12} {'error':>11} {'rel':>7} {'GN stderr':>11}"
                + ("  MC error" if self.mc_stderr else "")]
        flat = lambda d: [x for p in self.params for x in (d[p] if isinstance(d[p], list) else [d[p]])]  # noqa: E731
        labels = self.labels or list(self.params)
        mc = flat(self.mc_stderr) if self.mc_stderr else None
        for i, (lab, v, e, gn) in enumerate(zip(labels, flat(self.values), flat(self.total_stderr), flat(self.stderr))):
            rel = "" if lab == "g" else f"{e / abs(v):7.2%}" if v else "    inf"  # (g: the error is absolute)
            line = f"{lab:<11} {v:12.5g} {e:11.3g} {rel:>7} {gn:11.3g}"
            if mc:
                line += f"  {mc[i]:8.3g}"
            rows.append(line)
        if len(labels) == 2:
            rows.append(f"correlation {self.correlation[0][1]:+.3f}")
        elif len(labels) > 2:
            c, n = self.correlation, len(labels)
            big = 0.0 if n <= 4 else 0.9  # (many values: only the strong pairs)
            pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if abs(c[i][j]) > big]
            rows.append("correlation " + (", ".join(f"{labels[i]}/{labels[j]} {c[i][j]:+.3f}" for i, j in pairs)
                                          if pairs else f"every |r| <= {big}"))
        t = self.timings
        rows.append(
            f"{self.solver}: {self.iterations} iterations, {self.renders} renders"
            + (f" (up to {self.pairs} pairs per iteration)" if self.pairs > 1 else "")
            + f", {t['total']:.2f} s (solve {t['solve']:.2f} s, compile {t['compile']:.2f} s, "
            f"trace {t['trace'] + t['lower']:.2f} s), {self.result}" + (", interrupted" if self.interrupted else "")
        )
        if self.misfit is not None:
            rows.append(f"misfit {self.misfit:.3g} (a model that explains the target: 1 +- {self.misfit_sd:.2g})")
        rows += [f"warning: {w}" for w in self.warnings]
        return "\n".join(rows)
