"""Command line: ``jaxvpt render`` and ``jaxvpt export``.  Parsing only."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def use_all_cpu_cores() -> None:
    """Expose each CPU core as a JAX CPU device (before JAX's backends start).

    XLA runs one program on one core; ``render_progressive`` spreads chunk
    groups over devices, so this is how the CLI uses every core.  It only
    affects the CPU platform and does nothing once a backend is running.
    """
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # backends already initialised (e.g. called from a notebook)
        pass


def _render(args) -> None:
    use_all_cpu_cores()
    import jax

    from . import io
    from .render import render_progressive
    from .scene import load_scene

    scene = load_scene(
        args.scene, width=args.width, height=args.height, spp=args.spp, max_depth=args.max_depth,
        estimator=args.estimator, chunk=args.chunk,
    )
    out = Path(args.output)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"-o {out}: the output must be an .exr file (use --png for a preview)")
    key = jax.random.key(args.seed)
    stats = render_progressive(scene, key=key, progress=not args.quiet)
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


def _export(args) -> None:
    from . import io
    from .scene import load_scene

    scene = load_scene(args.scene)
    io.export_mesh(scene, args.output)
    print(f"wrote {args.output}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxvpt", description="Differentiable volumetric path tracer.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene to EXR (and optionally PNG)")
    r.add_argument("scene", help="scene TOML file")
    r.add_argument("-o", "--output", required=True, help="output .exr (linear RGB, float32)")
    r.add_argument("--png", help="also write a tone-mapped sRGB preview")
    r.add_argument("--exposure", type=float, default=1.0, help="PNG exposure multiplier (default 1)")
    r.add_argument("--spp", type=int)
    r.add_argument("--max-depth", type=int)
    r.add_argument("--estimator", choices=("seed", "freeflight"))
    r.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    r.add_argument("--width", type=int)
    r.add_argument("--height", type=int)
    r.add_argument("--chunk", type=int, help="paths per chunk (memory bound)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_render)

    e = sub.add_parser("export", help="export the analytic scene as a triangle mesh")
    e.add_argument("scene")
    e.add_argument("output", help="out.ply, out.obj or out.glb")
    e.set_defaults(func=_export)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, OSError) as e:  # SceneError is a ValueError
        print(f"jaxvpt {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxvpt {args.command}: interrupted; nothing written", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
