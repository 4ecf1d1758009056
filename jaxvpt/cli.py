"""Command line: ``jaxvpt render``, ``jaxvpt fit`` and ``jaxvpt export``.  Parsing only."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .fitting.config import RENDER_SETTINGS as FIT_RENDER_SETTINGS
from .fitting.driver import SOLVERS
from .fitting.volume.command import volume_flags
from .runtime.distributed import DistributedError
from .scene import settings


def use_all_cpu_cores() -> None:
    """Expose each CPU core as a JAX CPU device (before JAX's backends start): ``fit`` calls it,
    since one XLA program keeps about one core busy; ``render`` does not (a second device's
    compilation costs more than it saves, ``experiments/results/bench_distributed.md``).  It
    does nothing once a backend runs, or where ``JAX_NUM_CPU_DEVICES`` is set."""
    import jax

    if "JAX_NUM_CPU_DEVICES" in os.environ:  # the user's choice (e.g. 1: one device)
        return
    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # backends already initialised (e.g. called from a notebook)
        pass


def _join(args) -> bool:
    """Join a multi-process run if one is described (before JAX starts); whether this process writes."""
    from .runtime import distributed

    distributed.initialize(distributed.launch_settings(args.coordinator, args.num_processes, args.process_id),
                           timeout_s=args.join_timeout)
    return distributed.is_main()


def _render(args) -> None:
    main = _join(args)
    import jax

    from .io import files as io
    from .rendering.progressive import render_progressive
    from .scene import load_scene

    scene = load_scene(args.scene, **settings.from_flags(args, RENDER_FLAGS))
    out = Path(args.output)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"-o {out}: the output must be an .exr file (use --png for a preview)")
    key = jax.random.key(args.seed)
    stats = render_progressive(scene, key=key, progress=not args.quiet)
    if not main:  # every process holds the image; process 0 writes it
        return
    img = jax.device_get(stats.mean)
    io.write_exr(out, img)
    if args.png:
        io.write_png(args.png, img, exposure=args.exposure)
    paths = scene.width * scene.height * scene.spp
    print(
        f"wrote {out}: {scene.width}x{scene.height}, {scene.spp} spp, max_depth {scene.max_depth}, "
        f"{scene.estimator}; compile {stats.compile_s:.2f} s, render {stats.render_s:.2f} s, "
        f"{paths / stats.render_s / 1e6:.3f} M paths/s"
    )


def parse_init(text):
    """``--init`` text to start values: ``name=value`` pairs, a value ``r/g/b`` per channel."""
    out = {}
    for item in filter(None, (text or "").split(",")):
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--init {text!r}: expected name=value pairs, e.g. sigma_s=1e-3,sigma_t=2e-3,g=0.5")
        try:  # a/b/c: one value per channel (r/g/b) of a chromatic medium
            vals = [float(v) for v in value.split("/")]
        except ValueError:
            raise ValueError(f"--init: {name.strip()} = {value!r} is not a number (or r/g/b numbers)") from None
        out[name.strip()] = vals[0] if len(vals) == 1 else vals
    return out


def _fit(args) -> None:
    import time

    t0 = time.perf_counter()
    use_all_cpu_cores()  # the fit's renders spread over the cores (jaxvpt.runtime.devices)
    main = _join(args)  # (every process fits; process 0 reports and writes)

    def say(msg):
        if main:
            print(f"[{time.perf_counter() - t0:5.1f} s] {msg}", flush=True)

    default = "density" if args.views else "sigma_s,sigma_t"
    params = tuple(p.strip() for p in (args.params or default).split(",") if p.strip())
    if args.views or "density" in params:
        return _fit_volume(args, params, main, say)
    if len(args.target) > 1:
        raise ValueError(f"{len(args.target)} target images: several images are fitted as views of a density grid "
                         "(--views VIEWS.toml --params density); a coefficient fit takes one")
    args.target = args.target[0]
    say(f"loading {args.scene} and {args.target}")
    import jax

    from .fitting import FitConfig, fit, image_solver
    from .io import files as io
    from .scene import load_scene

    given = {k: v for k, v in settings.from_flags(args, FIT_FLAGS).items() if v is not None}
    scene = load_scene(args.scene, **{k: v for k, v in given.items() if k in ("width", "height")})
    config = FitConfig(**{k: v for k, v in given.items() if k not in ("width", "height")})
    solver = image_solver(params, tol=args.tol) if args.solver == "gn" else args.solver
    json_path = Path(args.json) if args.json else None

    def fmt(x, spec):  # a value, or r/g/b of a chromatic coefficient
        return "/".join(format(a, spec) for a in x) if isinstance(x, list) else format(x, spec)

    def progress(info):
        if not main:
            return
        if args.verbose:
            v, e, se = info["values"], info["estimate"], info["stderr"]
            print(f"iter {info['iteration']:3d}  loss {info['loss']:.6g}  " + "  ".join(f"{p} {fmt(v[p], '.6g')}"
                                                                                   for p in params)
                  + "  estimate " + " ".join(fmt(e[p], ".6g") + (f"±{fmt(se[p], '.2g')}" if se else "") for p in params)
                  + (f"  ({info['pairs']} render pairs)" if info.get("pairs", 1) > 1 else ""), flush=True)
        if json_path is not None:
            io.write_json(json_path, {"status": "running", **info})

    result = fit(scene, args.target, params=params, init=parse_init(args.init), solver=solver, config=config,
                 key=jax.random.key(args.seed), max_steps=args.max_steps, callback=progress, status=say,
                 progress=main and not (args.no_progress or args.verbose))
    if not main:
        return
    say("done")
    print(result.table())
    if json_path is not None:
        io.write_json(json_path, {"status": "interrupted" if result.interrupted else "done",
                                  "target": str(args.target), "scene": str(args.scene), **result.to_json()})
        print(f"wrote {json_path}")
    if args.plot:
        from .io.plot import plot_fit

        plot_fit(result, args.plot)
        print(f"wrote {args.plot}")
    if result.interrupted:
        raise KeyboardInterrupt


def _fit_volume(args, params, main, say) -> None:
    if not args.views:  # (a density-grid fit: jaxvpt.fitting.volume.command)
        raise ValueError("--params density fits a density grid from several views: give --views VIEWS.toml (one "
                         "[[view]] table with eye and look_at per target image)")
    from .fitting.volume.command import fit_views
    fit_views(args, params, {k: v for k, v in settings.from_flags(args, FIT_FLAGS).items() if v is not None}, main,
              say)


def _export(args) -> None:
    from .io import files as io
    from .scene import load_scene
    io.export_mesh(load_scene(args.scene), args.output)
    print(f"wrote {args.output}")


def _distributed_flags(p) -> None:
    g = p.add_argument_group("several processes or hosts (jax.distributed; docs/distributed.md)")
    g.add_argument("--coordinator", help="HOST:PORT of process 0's coordinator, the same in every process "
                                         "(it binds to this address only: use loopback or a private network)")
    g.add_argument("--num-processes", type=int, help="how many processes take part")
    g.add_argument("--process-id", type=int, help="this process's number, 0 .. N-1 (0 writes the outputs)")
    g.add_argument("--join-timeout", type=int, default=120,
                   help="seconds to wait for every process to join (default 120)")


RENDER_FLAGS = settings.NAMES
FIT_FLAGS = ("width", "height", "estimator") + FIT_RENDER_SETTINGS  # the fit renders at the target's size
FIT_HELP = {
    "width": "camera width (only its aspect with --height matters: the fit renders at its size)",
    "height": "camera height (see --width)",
    "spp": "samples per pixel of one render (default 4; each iteration renders 2)",
    "max_depth": "path depth (default 24)",
    "estimator": "estimator of the fit's renders (default: equiangular, freeflight where the start is dense)",
    "chunk": "paths traced at once (default: the scene's)",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxvpt", description="Differentiable volumetric path tracer.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene to EXR (and optionally PNG)")
    r.add_argument("scene", help="a scene TOML file, or a bundled scene's name (cornell_fog, nofog, thin, dense, "
                                 "white, droplet_fog, haze_rgb)")
    r.add_argument("-o", "--output", required=True, help="output .exr (linear RGB, float32)")
    r.add_argument("--png", help="also write a tone-mapped sRGB preview")
    r.add_argument("--exposure", type=float, default=1.0,
                   help="PNG display multiplier (default 1; the EXR is not scaled, the scene's camera.exposure "
                        "scales both)")
    r.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    settings.add_flags(r.add_argument_group("render settings (default: the scene file's; docs/scenes.md)"),
                       RENDER_FLAGS)
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _distributed_flags(r)
    r.set_defaults(func=_render)

    f = sub.add_parser("fit", help="fit sigma_s, sigma_t (and g, exposure, scale_height) of a scene to a target EXR, "
                                   "or a density grid to EXRs from several views")
    f.add_argument("target", nargs="+", help="target image (.exr, linear RGB); the fit renders at its size. With "
                                             "--views: one image per view, in the views file's order")
    f.add_argument("--scene", required=True, help="scene TOML or bundled scene's name (its medium values are the "
                                                  "default start)")
    f.add_argument("--params", default=None,
                   help="comma list of sigma_s, sigma_t, g, exposure, scale_height (default sigma_s,sigma_t); with "
                        "--views: density (the default) and optionally sigma_s (the albedo), g")
    f.add_argument("--init", help="start values, e.g. sigma_s=2e-4,sigma_t=5e-3,g=0.3,exposure=1.5; per channel "
                                  "of a coloured medium sigma_t=9e-4/1.3e-3/1.8e-3; scale_height=300 fits "
                                  "homogeneous fog as height fog")
    settings.add_flags(f.add_argument_group("the fit's render settings (docs/fitting.md)"), FIT_FLAGS, help=FIT_HELP)
    f.add_argument("--solver", choices=SOLVERS, default="gn",
                   help="gn: stochastic Gauss-Newton with averaging (default; no bias measurable in grey, "
                        "forward-scattering, coloured, dense or unknown-exposure fog; error bars calibrated except "
                        "in dense fits that end at --max-steps, about 1.4x too small: docs/fitting.md, 'Bias and "
                        "calibration, measured'); lm, bfgs, adam: optimistix on one fixed-key objective (biased at "
                        "low spp, for comparison)")
    f.add_argument("--tol", type=float, default=0.005,
                   help="gn: stop when the Monte Carlo error of the estimate is below this fraction (default 0.005)")
    f.add_argument("--max-steps", type=int, default=None,
                   help="iterations at most (default 128, 512 where g is fitted, 100 with --views)")
    f.add_argument("--seed", type=int, default=1, help="the fit's random seed (default 1)")
    f.add_argument("--json", help="write the result here (atomically, after every iteration)")
    f.add_argument("--plot", help="convergence plot (.png/.pdf)")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.add_argument("-v", "--verbose", action="store_true", help="one line per iteration instead of the bar")
    volume_flags(f)
    _distributed_flags(f)
    f.set_defaults(func=_fit)

    e = sub.add_parser("export", help="export the analytic scene as a triangle mesh")
    e.add_argument("scene")
    e.add_argument("output", help="out.ply, out.obj or out.glb")
    e.set_defaults(func=_export)
    return p


def _lost_a_process(e: Exception) -> bool:
    """Whether ``e`` is a collective that failed because another process is gone."""
    import jax

    return isinstance(e, jax.errors.JaxRuntimeError) and jax.process_count() > 1


def _runtime_message(e: Exception) -> str:
    text = str(e).replace("Error dispatching computation: ", "")
    return text.splitlines()[0][:300] if text else type(e).__name__


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from .runtime import cache

    cache.enable()  # the command line keeps compiled programs for the next run ($JAXVPT_CACHE_DIR)
    try:
        args.func(args)
    except (ValueError, OSError) as e:  # SceneError is a ValueError
        print(f"jaxvpt {args.command}: error: {e}", file=sys.stderr)
        return 2
    except DistributedError as e:
        print(f"jaxvpt {args.command}: error: {e}", file=sys.stderr)
        return 3
    except Exception as e:
        if not _lost_a_process(e):
            raise
        import jax

        print(f"jaxvpt {args.command}: error: process {jax.process_index()} of {jax.process_count()} lost contact "
              f"with another process of the run, which stopped or crashed (its log says why); nothing was written "
              f"by this one. ({_runtime_message(e)})", file=sys.stderr, flush=True)
        # JAX's exit handler would wait for the lost process (up to its heartbeat timeout) and then abort
        os._exit(3)
    except KeyboardInterrupt:
        what = "best result so far written" if args.command == "fit" else "nothing written"
        print(f"jaxvpt {args.command}: interrupted; {what}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
