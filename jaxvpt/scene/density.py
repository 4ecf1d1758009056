"""``medium.density``: a density grid file, read and checked (errors name the file and what is wrong)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .validate import fail


def load_density(where: str, value, base_dir) -> np.ndarray:
    """The ``(nz, ny, nx)`` float32 array of a ``.npy`` file (a path relative to ``base_dir``,
    the scene file's folder), every value finite and >= 0."""
    if not isinstance(value, str) or not value:
        fail(where, f"medium.density = {value!r} must be the path of a .npy file (a string)")
    path = Path(value)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        fail(where, f"medium.density: no such file {str(path)!r} (a relative path is relative to the scene file)")
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        fail(where, f"medium.density: {str(path)!r} is not a NumPy .npy array file ({e})")
    if not isinstance(a, np.ndarray):
        fail(where, f"medium.density: {str(path)!r} holds several arrays (an .npz); save one array with np.save")
    if a.dtype != np.float32:
        fail(where, f"medium.density: {path.name} holds {a.dtype} values; save it as float32 "
                    "(np.save(path, grid.astype(np.float32)))")
    if a.ndim != 3 or 0 in a.shape:
        fail(where, f"medium.density: {path.name} has shape {a.shape}; expected (nz, ny, nx), "
                    "three non-empty axes indexed [z, y, x]")
    bad = ~np.isfinite(a)
    if bad.any():
        fail(where, f"medium.density: {path.name} has {int(bad.sum())} non-finite values (first at [z, y, x] = "
                    f"{list(map(int, np.argwhere(bad)[0]))})")
    if (a < 0).any():
        fail(where, f"medium.density: {path.name} has {int((a < 0).sum())} negative values (the least is "
                    f"{float(a.min()):g} at [z, y, x] = {list(map(int, np.argwhere(a == a.min())[0]))}); "
                    "densities are >= 0")
    return a
