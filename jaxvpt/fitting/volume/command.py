"""``jaxvpt fit V0.exr V1.exr ... --views VIEWS.toml --params density``: the command line's
density-grid fit (the flags are parsed by :mod:`jaxvpt.cli`; ``given``: the render settings set)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from ...io import files as io
from ...scene import load_scene
from .driver import VolumeConfig, reconstruct
from .solver import DensityAdam

SAVE_EVERY = 10  # iterations between the grid's writes during a fit (--out-density)


def fit_views(args, params, given: dict, main: bool, say) -> None:
    """``jaxvpt fit V0.exr V1.exr ... --views VIEWS.toml --params density``: a density-grid fit."""
    say(f"loading {args.scene}, {len(args.target)} target image(s) and {args.views}")
    scene = load_scene(args.scene, **{k: v for k, v in given.items() if k in ("width", "height")})
    config = VolumeConfig(**{k: given[k] for k in ("spp", "max_depth") if k in given})
    defaults = DensityAdam()
    solver = DensityAdam(learning_rate=args.learning_rate or defaults.learning_rate,
                         smoothness=defaults.smoothness if args.smoothness is None else args.smoothness,
                         max_steps=args.max_steps or defaults.max_steps,
                         coarse_levels=defaults.coarse_levels if args.coarse_levels is None else args.coarse_levels)
    json_path = Path(args.json) if args.json else None
    out = Path(args.out_density) if args.out_density else None
    if out is not None and out.suffix != ".npy":
        raise ValueError(f"--out-density {out}: the grid is written as a NumPy .npy file")
    history = []

    def write_grid(density):
        with io.atomic_path(out) as tmp:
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
        if out is not None and "density" in info["values"] and info["iteration"] % SAVE_EVERY == 0:
            write_grid(info["values"]["density"])  # (a killed fit keeps a recent grid)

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
    if json_path is not None:
        io.write_json(json_path, {"status": "interrupted" if result.interrupted else "done",
                                  "targets": [str(t) for t in args.target], "scene": str(args.scene),
                                  "views": str(args.views), **result.to_json()})
        print(f"wrote {json_path}")
    if result.interrupted:
        raise KeyboardInterrupt
