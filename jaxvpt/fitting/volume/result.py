"""``VolumeFit``: what a density-grid fit returns."""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class VolumeFit:
    """The fitted values (``values["density"]``: the ``(nz, ny, nx)`` float32 grid; ``sigma_s``
    and ``g`` where fitted), the loss history (``loss``: the estimated relative squared
    error of the views, ``prior``: the smoothness term, ``time``: seconds since the call),
    and how the fit ended."""

    values: dict
    params: tuple
    history: dict
    iterations: int
    interrupted: bool
    compile_s: Optional[float]  # from the call to the end of the first iteration (compilation, mostly)
    total_s: float
    views: int

    @property
    def density(self) -> Optional[np.ndarray]:
        d = self.values.get("density")
        return None if d is None else np.asarray(d, np.float32)

    def to_json(self) -> dict:
        out = {k: np.asarray(v).tolist() for k, v in self.values.items() if k != "density"}
        if self.density is not None:
            d = self.density
            out["density_stats"] = dict(shape=list(d.shape), min=float(d.min()), max=float(d.max()),
                                        mean=float(d.mean()))
        return dict(params=list(self.params), views=self.views, iterations=self.iterations,
                    interrupted=self.interrupted, compile_s=self.compile_s, total_s=self.total_s, **out,
                    history=self.history)

    def table(self) -> str:
        rows = [f"density-grid fit of {', '.join(self.params)} from {self.views} views: {self.iterations} iterations"
                f"{' (interrupted)' if self.interrupted else ''}, {self.total_s:.1f} s "
                f"(first iteration, compilation included, {self.compile_s or 0:.1f} s)",
                f"  loss (relative squared error) {self.history['loss'][0]:.4g} -> {self.history['loss'][-1]:.4g}"]
        if self.density is not None:
            d = self.density
            rows.append(f"  density {d.shape[0]}x{d.shape[1]}x{d.shape[2]}: min {d.min():.4g}, mean {d.mean():.4g}, "
                        f"max {d.max():.4g}")
        for k in ("sigma_s", "g"):
            if k in self.values:
                rows.append(f"  {k} {np.array2string(np.asarray(self.values[k]), precision=5)}")
        return "\n".join(rows)
