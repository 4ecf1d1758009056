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
    and how the fit ended.  With ``replicas`` > 1 (``VolumeConfig.replicas``) the values are the
    replicas' mean, ``stderr`` holds its Monte Carlo error per value (the same shapes) and the
    history runs through the replicas one after another (``history["replica"]``)."""

    values: dict
    params: tuple
    history: dict
    iterations: int
    interrupted: bool
    compile_s: Optional[float]  # from the call to the end of the first iteration (compilation, mostly)
    total_s: float
    views: int
    replicas: int = 1
    stderr: Optional[dict] = None

    @property
    def density(self) -> Optional[np.ndarray]:
        d = self.values.get("density")
        return None if d is None else np.asarray(d, np.float32)

    @property
    def density_stderr(self) -> Optional[np.ndarray]:
        """The grid's Monte Carlo error per voxel (None without replicas)."""
        d = None if self.stderr is None else self.stderr.get("density")
        return None if d is None else np.asarray(d, np.float32)

    def to_json(self) -> dict:
        out = {k: np.asarray(v).tolist() for k, v in self.values.items() if k != "density"}
        if self.density is not None:
            d = self.density
            out["density_stats"] = dict(shape=list(d.shape), min=float(d.min()), max=float(d.max()),
                                        mean=float(d.mean()))
        if self.stderr is not None:
            out["stderr"] = {k: np.asarray(v).tolist() for k, v in self.stderr.items() if k != "density"}
            if self.density_stderr is not None:
                out["density_stderr_stats"] = _relative_stats(self.density_stderr, self.density)
        return dict(params=list(self.params), views=self.views, replicas=self.replicas, iterations=self.iterations,
                    interrupted=self.interrupted, compile_s=self.compile_s, total_s=self.total_s, **out,
                    history=self.history)

    def table(self) -> str:
        reps = f" ({self.replicas} replicas, their mean)" if self.replicas > 1 else ""
        rows = [f"density-grid fit of {', '.join(self.params)} from {self.views} views{reps}: {self.iterations} "
                "iterations"
                f"{' (interrupted)' if self.interrupted else ''}, {self.total_s:.1f} s "
                f"(first iteration, compilation included, {self.compile_s or 0:.1f} s)",
                f"  loss (relative squared error) {self.history['loss'][0]:.4g} -> {self.history['loss'][-1]:.4g}"]
        if self.density is not None:
            d = self.density
            rows.append(f"  density {d.shape[0]}x{d.shape[1]}x{d.shape[2]}: min {d.min():.4g}, mean {d.mean():.4g}, "
                        f"max {d.max():.4g}")
            if self.density_stderr is not None:
                st = _relative_stats(self.density_stderr, d)
                rows.append(f"  its Monte Carlo error over the voxels (relative): median {st['median']:.3g}, "
                            f"90th percentile {st['p90']:.3g}, max {st['max']:.3g}")
        for k in ("sigma_s", "g"):
            if k in self.values:
                err = "" if self.stderr is None else f" +- {np.array2string(np.asarray(self.stderr[k]), precision=3)}"
                rows.append(f"  {k} {np.array2string(np.asarray(self.values[k]), precision=5)}{err}")
        return "\n".join(rows)


def _relative_stats(stderr, density) -> dict:
    """The voxels' relative errors ``stderr / density``: median, 90th percentile, max."""
    rel = np.asarray(stderr, np.float64) / np.maximum(np.asarray(density, np.float64), 1e-30)
    return dict(median=float(np.median(rel)), p90=float(np.percentile(rel, 90)), max=float(rel.max()))
