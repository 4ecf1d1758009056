"""Command line: ``jaxvpt render``, ``jaxvpt fit`` and ``jaxvpt export``.  Parsing only."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .distributed import DistributedError
from .fit.driver import SOLVERS
from .medium import ESTIMATORS
from .scene import MIS_HEURISTICS, SAMPLERS


def use_all_cpu_cores() -> None:
    """Expose each CPU core as a JAX CPU device (before JAX's backends start).

    ``fit`` calls it: one XLA program keeps about one core busy, and the fit's
    renders spread their paths over the devices in one program
    (:mod:`jaxvpt.devices`).  ``render`` does not: on two cores two devices
    render 1.1x as fast but compile 1.4 s longer, a loss for the default
    render (``python experiments/bench_distributed.py``); set
    ``JAX_NUM_CPU_DEVICES`` for long renders.  It only affects the CPU platform
    and does nothing once a backend is running, or where ``JAX_NUM_CPU_DEVICES`` is set.
    """
    import jax

    if "JAX_NUM_CPU_DEVICES" in os.environ:  # the user's choice (e.g. 1: one device)
        return
    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # backends already initialised (e.g. called from a notebook)
        pass


def _join(args) -> bool:
    """Join a run of several processes where the flags or the environment describe one
    (before anything uses JAX); whether this process writes the outputs."""
    from . import distributed

    distributed.initialize(distributed.launch_settings(args.coordinator, args.num_processes, args.process_id),
                           timeout_s=args.join_timeout)
    return distributed.is_main()


def _render(args) -> None:
    main = _join(args)
    import jax

    from . import io
    from .progressive import render_progressive
    from .scene import load_scene

    scene = load_scene(
        args.scene, width=args.width, height=args.height, spp=args.spp, max_depth=args.max_depth,
        estimator=args.estimator, chunk=args.chunk, mis=args.mis, rr_depth=args.rr_depth,
        thin_depth=args.thin_depth, thin_levels=args.thin_levels, sampler=args.sampler,
    )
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
    use_all_cpu_cores()  # the fit's renders spread over the cores (jaxvpt.devices)
    main = _join(args)  # (every process fits; process 0 reports and writes)

    def say(msg):
        if main:
            print(f"[{time.perf_counter() - t0:5.1f} s] {msg}", flush=True)

    say(f"loading {args.scene} and {args.target}")
    import jax

    from . import io
    from .fit import FitConfig, fit, image_solver
    from .scene import load_scene

    scene = load_scene(args.scene, width=args.width, height=args.height, chunk=args.chunk)
    params = tuple(p.strip() for p in args.params.split(",") if p.strip())
    config = FitConfig(**{k: v for k, v in (("spp", args.spp), ("max_depth", args.max_depth),
                                            ("estimator", args.estimator)) if v is not None})
    solver = image_solver(tol=args.tol) if args.solver == "gn" else args.solver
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
        from .plot import plot_fit

        plot_fit(result, args.plot)
        print(f"wrote {args.plot}")
    if result.interrupted:
        raise KeyboardInterrupt


def _export(args) -> None:
    from . import io
    from .scene import load_scene

    scene = load_scene(args.scene)
    io.export_mesh(scene, args.output)
    print(f"wrote {args.output}")


def _distributed_flags(p) -> None:
    g = p.add_argument_group("several processes or hosts (jax.distributed; docs/distributed.md)")
    g.add_argument("--coordinator", help="HOST:PORT of process 0's coordinator, the same in every process "
                                         "(it binds to this address only: use loopback or a private network)")
    g.add_argument("--num-processes", type=int, help="how many processes take part")
    g.add_argument("--process-id", type=int, help="this process's number, 0 .. N-1 (0 writes the outputs)")
    g.add_argument("--join-timeout", type=int, default=120,
                   help="seconds to wait for every process to join (default 120)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxvpt", description="Differentiable volumetric path tracer.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene to EXR (and optionally PNG)")
    r.add_argument("scene", help="scene TOML file")
    r.add_argument("-o", "--output", required=True, help="output .exr (linear RGB, float32)")
    r.add_argument("--png", help="also write a tone-mapped sRGB preview")
    r.add_argument("--exposure", type=float, default=1.0, help="PNG display multiplier (default 1; the EXR is not scaled, the scene's camera.exposure scales both)")
    r.add_argument("--spp", type=int)
    r.add_argument("--max-depth", type=int)
    r.add_argument("--estimator", choices=ESTIMATORS)
    r.add_argument("--mis", choices=MIS_HEURISTICS, help="MIS heuristic of freeflight+equiangular")
    r.add_argument("--rr-depth", type=int, help="Russian roulette after this many scattering events (0: off)")
    r.add_argument("--thin-depth", type=int,
                   help="path thinning: every this many bounces a random quarter of the paths goes on (0: off)")
    r.add_argument("--thin-levels", type=int, help="thin at most this many times (0: down to max_depth)")
    r.add_argument("--sampler", choices=SAMPLERS,
                   help="stratified: each pixel's camera jitter and first bounce are a Latin hypercube")
    r.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    r.add_argument("--width", type=int)
    r.add_argument("--height", type=int)
    r.add_argument("--chunk", type=int, help="paths per chunk (memory bound)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _distributed_flags(r)
    r.set_defaults(func=_render)

    f = sub.add_parser("fit", help="fit sigma_s, sigma_t (and g, exposure) of a scene to a target EXR")
    f.add_argument("target", help="target image (.exr, linear RGB); the fit renders at its size")
    f.add_argument("--scene", required=True, help="scene TOML (its medium values are the default start)")
    f.add_argument("--width", type=int, help="camera width (only its aspect with --height matters: the target's "
                                             "size is used)")
    f.add_argument("--height", type=int, help="camera height (see --width)")
    f.add_argument("--params", default="sigma_s,sigma_t",
                   help="comma list of sigma_s, sigma_t, g, exposure (default sigma_s,sigma_t)")
    f.add_argument("--init", help="start values, e.g. sigma_s=2e-4,sigma_t=5e-3,g=0.3,exposure=1.5; per channel "
                                  "of a coloured medium sigma_t=9e-4/1.3e-3/1.8e-3")
    f.add_argument("--spp", type=int, help="samples per pixel of one render (default 4; each iteration renders 2)")
    f.add_argument("--max-depth", type=int, help="path depth (default 24)")
    f.add_argument("--estimator", choices=ESTIMATORS,
                   help="estimator of the fit's renders (default: equiangular, freeflight where the start is dense)")
    f.add_argument("--solver", choices=SOLVERS, default="gn",
                   help="gn: stochastic Gauss-Newton with averaging (default, unbiased); lm, bfgs, adam: "
                        "optimistix on one fixed-key objective (biased at low spp, for comparison)")
    f.add_argument("--tol", type=float, default=0.005,
                   help="gn: stop when the Monte Carlo error of the estimate is below this fraction (default 0.005)")
    f.add_argument("--max-steps", type=int, default=128, help="iterations at most (default 128)")
    f.add_argument("--seed", type=int, default=1, help="the fit's random seed (default 1)")
    f.add_argument("--chunk", type=int, help="paths per chunk (memory bound)")
    f.add_argument("--json", help="write the result here (atomically, after every iteration)")
    f.add_argument("--plot", help="convergence plot (.png/.pdf)")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.add_argument("-v", "--verbose", action="store_true", help="one line per iteration instead of the bar")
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
