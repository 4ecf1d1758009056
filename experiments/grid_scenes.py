"""The density grids of the bundled grid scenes: ``blobs.toml``'s two smoke blobs over a thin
layer on the floor, sampled at the voxel centres of its grid over the room.

    python experiments/grid_scenes.py            # writes jaxvpt/scene/bundled/blobs.npy (16^3)
    python experiments/grid_scenes.py --n 32 --out /tmp/blobs32.npy

The field is smooth, so grids of other sizes sample the same density (the recovery study
renders its targets from a finer one than it fits).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

# blobs.toml's medium box: 1 mm inside the walls, 0.1 mm below the ceiling (the light, 0.3 mm below it, is in the fog)
BOX_MIN, BOX_MAX = (1.0, 1.0, 1.0), (555.0, 548.7, 558.2)
BLOBS = (((180.0, 320.0, 250.0), 70.0, 1.0), ((390.0, 420.0, 380.0), 55.0, 0.8))  # centre, radius (sd), peak
LAYER = (0.3, 60.0)  # the floor layer: density at the floor and its e-fold height


def blobs_density(x, y, z):
    """The density at points (mm), 0..1."""
    rho = LAYER[0] * np.exp(-y / LAYER[1])
    for (cx, cy, cz), r, peak in BLOBS:
        rho = rho + peak * np.exp(-((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) / (2 * r * r))
    return rho


def grid(n: int = 16, shape=None) -> np.ndarray:
    """The density at the centres of an ``(nz, ny, nx)`` grid over the box, float32."""
    nz, ny, nx = shape or (n, n, n)
    axes = [lo + (np.arange(m) + 0.5) / m * (hi - lo) for lo, hi, m in zip(BOX_MIN, BOX_MAX, (nx, ny, nz))]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return blobs_density(x, y, z).astype(np.float32)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=16, help="voxels per axis (default 16)")
    bundled = Path(__file__).resolve().parent.parent / "jaxvpt/scene/bundled"
    p.add_argument("--out", type=Path, default=bundled / "blobs.npy", help="where (default: the bundled blobs.npy)")
    a = p.parse_args(argv)
    np.save(a.out, grid(a.n))
    print(f"wrote {a.out} ({a.n}^3, max {grid(a.n).max():.3f})")


if __name__ == "__main__":
    main()
