"""``jaxvpt fit V0.exr V1.exr ... --views VIEWS.toml --params density``: the command line's
density-grid fit (:func:`volume_flags` adds its flags to :mod:`jaxvpt.cli`'s ``fit``; ``given``: the render
settings set)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from ...io import files as io
from ...scene import load_scene
from .driver import VolumeConfig, reconstruct
from .solver import DensityAdam

SAVE_EVERY = 10  # iterations between the grid's writes during a fit (--out-density)


def volume_flags(parser) -> None:
    """The flags of ``jaxvpt fit --views`` (an argument group of the ``fit`` parser)."""
    v = parser.add_argument_group("density grids from several views (docs/fitting.md, 'Density grids')")
    v.add_argument("--views", help="TOML file with one [[view]] table (eye, look_at, optionally up and fov) per "
                                   "target; the scene's medium.density grid is the start and sets the grid's shape")
    v.add_argument("--out-density", help="write the fitted grid here (.npy, float32 (nz, ny, nx); also when "
                                         "interrupted)")
    v.add_argument("--smoothness", type=float, default=None,
                   help="weight of the smoothness prior on the density (default: DensityAdam's)")
    v.add_argument("--learning-rate", type=float, default=None,
                   help="Adam's first step size in log density (default: DensityAdam's)")
    v.add_argument("--coarse-levels", type=int, default=None,
                   help="coarse to fine: fit grids of 1/2, 1/4, ... the voxels per axis first (default: DensityAdam's)")
    v.add_argument("--replicas", type=int, default=None,
                   help="independent fits whose mean is the result and whose spread its Monte Carlo error bars "
                        "(default 1: no error bars; R replicas take R times as long)")
    v.add_argument("--out-density-stderr", help="with --replicas 2 or more: write the grid's Monte Carlo error per "
                                                "voxel here (.npy, like --out-density)")


def fit_views(args, params, given: dict, main: bool, say) -> None:
    """``jaxvpt fit V0.exr V1.exr ... --views VIEWS.toml --params density``: a density-grid fit."""
    say(f"loading {args.scene}, {len(args.target)} target image(s) and {args.views}")
    scene = load_scene(args.scene, **{k: v for k, v in given.items() if k in ("width", "height")})
    config = VolumeConfig(**{k: given[k] for k in ("spp", "max_depth") if k in given},
                          **({} if args.replicas is None else {"replicas": args.replicas}))
    defaults = DensityAdam()
    solver = DensityAdam(learning_rate=args.learning_rate or defaults.learning_rate,
                         smoothness=defaults.smoothness if args.smoothness is None else args.smoothness,
                         max_steps=args.max_steps or defaults.max_steps,
                         coarse_levels=defaults.coarse_levels if args.coarse_levels is None else args.coarse_levels)
    json_path = Path(args.json) if args.json else None
    out = Path(args.out_density) if args.out_density else None
    out_se = Path(args.out_density_stderr) if args.out_density_stderr else None
    for flag, path in (("--out-density", out), ("--out-density-stderr", out_se)):
        if path is not None and path.suffix != ".npy":
            raise ValueError(f"{flag} {path}: the grid is written as a NumPy .npy file")
    if out_se is not None and config.replicas < 2:
        raise ValueError("--out-density-stderr: one fit has no error bars; give --replicas 2 or more")
    history = []

    def write_grid(density, path=out):
        with io.atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, np.asarray(density, np.float32))

    def progress(info):
        history.append(info["loss"])
        if not main:
            return
        if args.verbose:
            print(f"iter {info['iteration']:3d}  loss {info['loss']:.6g}  prior {info['prior']:.4g}", flush=True)
        if json_path is not None:
            io.write_json(json_path, {"status": "running", **{k: v for k, v in info.items() if k != "values"},
                                      "history": {"loss": history}})
        if out is not None and "density" in info["values"] and info["iteration"] % SAVE_EVERY == 0 \
                and info["replica"] == 0:
            write_grid(info["values"]["density"])  # (a killed fit keeps a recent grid: the first replica's)

    result = reconstruct(scene, list(args.target), args.views, params=params, solver=solver, config=config,
                         key=jax.random.key(args.seed), callback=progress, status=say,
                         progress=main and not (args.no_progress or args.verbose))
    if not main:
        return
    say("interrupted: keeping the last grid" if result.interrupted else "done")
    print(result.table())
    if out is not None and result.density is not None:
        write_grid(result.density)
        print(f"wrote {out}")
    if out_se is not None and result.density_stderr is not None:
        write_grid(result.density_stderr, out_se)
        print(f"wrote {out_se}")
    if json_path is not None:
        io.write_json(json_path, {"status": "interrupted" if result.interrupted else "done",
                                  "targets": [str(t) for t in args.target], "scene": str(args.scene),
                                  "views": str(args.views), **result.to_json()})
        print(f"wrote {json_path}")
    if result.interrupted:
        raise KeyboardInterrupt
