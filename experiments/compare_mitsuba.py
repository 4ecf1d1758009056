"""jaxvpt side by side with Mitsuba 3 on the same foggy Cornell box.

    pip install -e '.[mitsuba]'      # the optional extra (Mitsuba 3 and Dr.Jit)
    python experiments/compare_mitsuba.py                 # 64x64, 256 spp, max_depth 8
    python experiments/compare_mitsuba.py --size 32 --spp 64 --scene thin

Builds the jaxvpt scene in Mitsuba (``volpath``): walls and blocks two-sided
diffuse, the light a one-sided ``area`` emitter on a black rectangle, the fog
a ``homogeneous`` medium (isotropic phase, or ``hg`` with the scene's ``g``:
Mitsuba's ``g > 0`` also scatters forward; height fog: a ``heterogeneous`` medium whose
``sigma_t`` is a 1 x 1024 x 1 ``gridvolume`` of its profile along y) attached as interior and exterior of every
shape and as the sensor's medium, bounded by a null-BSDF box around the fog
region (0.5 units outside the walls, so that its faces never coincide with a
wall).  jaxvpt's max_depth D (scattering events) is Mitsuba's max_depth D + 1;
Russian roulette is off in both.  Renders both at equal settings in the same
run and reports:

(a) the per-pixel z-test of the two images (Mitsuba's per-pixel standard
    error from ``--mi-passes`` independent passes);
(b) paths/s of each (compile/JIT warm-up excluded: each is timed on its
    second render) and the relative RMSE of each at equal time against a
    high-spp jaxvpt reference (``freeflight+equiangular``; ``freeflight`` in a density grid).

Mitsuba's ``llvm_ad_rgb`` variant needs a libLLVM newer than Debian's LLVM 15.
Dr.Jit takes one from ``DRJIT_LIBLLVM_PATH``; if that is unset this script
looks for the one the Rust toolchain ships (``~/.rustup/.../libLLVM*.so``).
If none loads it falls back to ``scalar_rgb`` and says so.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
from provenance import head_commit, stored_commit  # noqa: E402

GRID_SCENES = ("blobs",)  # scenes with a density grid (rendered by free flight only)


def libllvm_candidates():
    """DRJIT_LIBLLVM_PATH if set, else the libLLVMs the Rust toolchains ship, else Dr.Jit's default."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return [os.environ["DRJIT_LIBLLVM_PATH"]]
    found = glob.glob(os.path.expanduser("~/.rustup/toolchains/*/lib/libLLVM*.so*"))
    return sorted(found, key=lambda f: (".so." not in f, f)) + [None]


PROBE = """
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
d = mi.cornell_box()
d["integrator"] = {"type": "volpath"}
d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = 8
mi.render(mi.load_dict(d), spp=1)
"""


def pick_variant(want):
    """Set Mitsuba's variant; llvm_ad_rgb only if a probe render in a child process works
    (a too-old libLLVM aborts the process, which no try/except can catch)."""
    import subprocess

    note = None
    if want == "llvm_ad_rgb":
        errors = []
        for lib in libllvm_candidates():
            env = dict(os.environ, **({"DRJIT_LIBLLVM_PATH": lib} if lib else {}))
            r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=300)
            if r.returncode == 0:
                if lib:
                    os.environ["DRJIT_LIBLLVM_PATH"] = lib  # before Dr.Jit is imported
                break
            errors.append(f"{lib or 'default libLLVM'}: {(r.stderr.strip().splitlines() or ['no output'])[0][:100]}")
        else:
            note = "llvm_ad_rgb unavailable (" + "; ".join(errors) + "); fell back to scalar_rgb"
            want = "scalar_rgb"
    import mitsuba as mi

    mi.set_variant(want)
    return mi, want, note


def _frame(mi, corner, e1, e2):
    """Transform taking Mitsuba's rectangle ([-1, 1]^2, normal +z) onto corner + u e1 + v e2."""
    c = np.asarray(corner, np.float64) + 0.5 * (np.asarray(e1) + np.asarray(e2))
    n = np.cross(e1, e2)
    n = n / np.linalg.norm(n)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = 0.5 * np.asarray(e1), 0.5 * np.asarray(e2), n, c
    return mi.ScalarTransform4f(m.tolist())


def height_grid(mi, med, sigma_t, lo, hi, n: int = 1024):
    """Height fog as Mitsuba's ``gridvolume``: ``sigma_t exp(-(y - base) / H)`` at the centres
    of ``n`` cells along y over ``[lo, hi]`` (1 x n x 1, per channel), trilinear; the
    interpolation's relative error is about ``(h / H)^2 / 8`` for cells of height ``h``
    (6e-7 at 0.54 mm and H = 250 mm)."""
    y = lo[1] + (np.arange(n) + 0.5) / n * (hi[1] - lo[1])
    rho = np.exp(-(y - float(med.base)) / float(med.scale_height))
    grid = (rho[:, None] * np.asarray(sigma_t, np.float64)[None, :]).astype(np.float32).reshape(1, n, 1, 3)
    T = mi.ScalarTransform4f().translate(lo.tolist()) @ mi.ScalarTransform4f().scale((hi - lo).tolist())
    return {"type": "gridvolume", "grid": mi.VolumeGrid(grid), "to_world": T}


def density_grid(mi, med, sigma_t, lo, hi):
    """A density grid as Mitsuba's ``gridvolume`` of ``sigma_t`` times the same array over the
    same box (both index [z, y, x], values at cell centres, trilinear, clamped)."""
    rho = np.asarray(med.density, np.float64)
    grid = (rho[..., None] * np.asarray(sigma_t, np.float64)).astype(np.float32)
    T = mi.ScalarTransform4f().translate(lo.tolist()) @ mi.ScalarTransform4f().scale((hi - lo).tolist())
    return {"type": "gridvolume", "grid": mi.VolumeGrid(grid), "to_world": T}


def mitsuba_scene(mi, scene, spp, max_depth, pad=0.5):
    """The jaxvpt Scene (values read back from its leaves) as a Mitsuba scene dict."""
    med = scene.medium
    q, b, lt, cam = scene.quads, scene.boxes, scene.lights, scene.camera
    d = {"type": "scene"}
    medium_ref = None
    if med is not None:
        # grey or per channel (coloured fog: Mitsuba's RGB sigma_t and albedo)
        st, ss = (np.broadcast_to(np.asarray(x, np.float64), (3,)) for x in (med.sigma_t, med.sigma_s))
        albedo = [float(s / t) if t > 0 else 0.0 for s, t in zip(ss, st)]
        sigma_t = float(st[0]) if np.ndim(med.sigma_t) == 0 else {"type": "rgb", "value": st.tolist()}
        pad = 0.0 if med.tracked else pad  # (a grid's box is its own: Mitsuba would clamp the grid into a pad)
        lo, hi = np.asarray(med.bounds.lo, np.float64) - pad, np.asarray(med.bounds.hi, np.float64) + pad
        d["fog"] = {
            "type": "homogeneous",
            "sigma_t": sigma_t,
            "albedo": {"type": "rgb", "value": albedo},
            "phase": {"type": "isotropic"} if med.g is None else {"type": "hg", "g": float(med.g)},
            "scale": 1.0,
        }
        if med.height_profile:  # a heterogeneous medium whose sigma_t is a grid along y
            d["fog"] |= {"type": "heterogeneous", "sigma_t": height_grid(mi, med, st, lo, hi)}
        elif med.tracked:  # the same density grid
            d["fog"] |= {"type": "heterogeneous", "sigma_t": density_grid(mi, med, st, lo, hi)}
        medium_ref = {"type": "ref", "id": "fog"}
        m = np.eye(4)
        m[:3, :3] = np.diag(0.5 * (hi - lo))
        m[:3, 3] = 0.5 * (hi + lo)
        d["fog_boundary"] = {
            "type": "cube",
            "to_world": mi.ScalarTransform4f(m.tolist()),
            "bsdf": {"type": "null"},
            "interior": medium_ref,
        }

    def media(shape):
        if medium_ref is not None:
            shape["interior"] = medium_ref
            shape["exterior"] = medium_ref
        return shape

    def diffuse(rgb):
        return {
            "type": "twosided",
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [float(x) for x in rgb]}},
        }

    for i in range(q.count):
        d[f"quad{i}"] = media(
            {
                "type": "rectangle",
                "to_world": _frame(mi, q.corner[i], q.edge1[i], q.edge2[i]),
                "bsdf": diffuse(q.albedo[i]),
            }
        )
    for j in range(b.count):
        c, s, yaw = np.asarray(b.center[j], np.float64), np.asarray(b.size[j], np.float64), float(b.yaw[j])
        # jaxvpt's local->world: x = u cos - w sin, z = u sin + w cos (a rotation by -yaw about +y)
        T = (
            mi.ScalarTransform4f().translate(c.tolist())
            @ mi.ScalarTransform4f().rotate([0, 1, 0], -math.degrees(yaw))
            @ mi.ScalarTransform4f().scale((0.5 * s).tolist())
        )
        d[f"box{j}"] = media({"type": "cube", "to_world": T, "bsdf": diffuse(b.albedo[j])})
    for k in range(lt.count):
        d[f"light{k}"] = media(
            {
                "type": "rectangle",
                "to_world": _frame(mi, lt.corner[k], lt.edge1[k], lt.edge2[k]),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [float(x) for x in lt.radiance[k]]}},
            }
        )
    sensor = {
        "type": "perspective",
        "fov": float(cam.fov),
        "fov_axis": "y",
        "to_world": mi.ScalarTransform4f().look_at(
            origin=[float(x) for x in cam.eye], target=[float(x) for x in cam.look_at], up=[float(x) for x in cam.up]
        ),
        "sampler": {"type": "independent", "sample_count": spp},
        "film": {
            "type": "hdrfilm",
            "width": scene.width,
            "height": scene.height,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
    }
    eye = np.asarray(cam.eye, np.float64)
    if medium_ref is not None and np.all((eye > np.asarray(med.bounds.lo)) & (eye < np.asarray(med.bounds.hi))):
        sensor["medium"] = medium_ref  # (a camera outside the fog box sees through vacuum up to it)
    d["sensor"] = sensor
    d["integrator"] = {
        "type": "volpath" if med is not None else "path",
        "max_depth": max_depth + 1,
        "rr_depth": max_depth + 100,
    }
    return d


def mitsuba_render(mi, s, spp, seed):
    t = time.perf_counter()
    img = np.asarray(mi.render(s, spp=spp, seed=seed), np.float64)[..., :3]
    return img, time.perf_counter() - t


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="cornell_fog")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--spp", type=int, default=256)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--mi-passes", type=int, default=32, help="independent Mitsuba passes (for its per-pixel stderr)")
    p.add_argument("--variant", default="llvm_ad_rgb", help="llvm_ad_rgb (falls back to scalar_rgb) or scalar_rgb")
    p.add_argument("--estimator", default=None,
                   help="jaxvpt estimator (default: freeflight+equiangular; freeflight in a density grid)")
    p.add_argument("--ref-spp", type=int, default=4096)
    p.add_argument("--j-repeats", type=int, default=5, help="jaxvpt renders timed (median; the first is compared)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument(
        "--report-only", action="store_true", help="rewrite the markdown from --out's JSON (no Mitsuba needed)"
    )
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.estimator is None:
        args.estimator = "freeflight" if args.scene in GRID_SCENES else "freeflight+equiangular"
    if args.report_only:
        path = args.out / f"{result_stem(args.scene, args.estimator)}.json"
        print(write_report(json.loads(path.read_text()), path))
        return
    try:
        mi, variant, note = pick_variant(args.variant)
    except ImportError:
        sys.exit("compare_mitsuba.py needs Mitsuba 3: pip install -e '.[mitsuba]'")
    import jax

    import jaxvpt
    from jaxvpt import io

    kw = dict(width=args.size, height=args.size, max_depth=args.max_depth)
    scene = jaxvpt.load_scene(ROOT / "scenes" / f"{args.scene}.toml", spp=args.spp, estimator=args.estimator, **kw)
    paths = args.size * args.size * args.spp

    # jaxvpt: compile, then time renders with other keys (median); the first gives the image
    jaxvpt.render_stats(scene, key=jax.random.key(0)).mean.block_until_ready()
    j_times = []
    for i in range(args.j_repeats):
        t = time.perf_counter()
        r = jaxvpt.render_stats(scene, key=jax.random.key(1 + i))
        jax.block_until_ready(r)
        j_times.append(time.perf_counter() - t)
        if i == 0:
            jr = r
    jm, jse = np.asarray(jr.mean, np.float64), np.asarray(jr.stderr, np.float64)
    t_j = statistics.median(j_times)

    # Mitsuba: passes of spp / passes each (first one warms the JIT), per-pixel stderr from the passes
    per = args.spp // args.mi_passes
    d = mi.load_dict(mitsuba_scene(mi, scene, per, args.max_depth))  # loaded once, rendered per pass
    mitsuba_render(mi, d, per, seed=999)  # warm-up (kernel compilation)
    imgs, times = [], []
    for i in range(args.mi_passes):
        img, dt = mitsuba_render(mi, d, per, seed=i)
        imgs.append(img)
        times.append(dt)
    mm = np.mean(imgs, axis=0)
    mse_ = np.std(imgs, axis=0, ddof=1) / np.sqrt(len(imgs))
    t_m = sum(times)

    se = np.sqrt(jse**2 + mse_**2)
    ok = se > 0
    z = (jm[ok] - mm[ok]) / se[ok]
    from scipy import special

    p = special.erfc(np.abs(z) / np.sqrt(2))
    n = int(ok.sum())
    # the image total per channel: catches a small bias spread over every pixel
    m_tot = np.sum(imgs, axis=(1, 2))  # (passes, 3)
    z_total = (jm.sum((0, 1)) - m_tot.mean(0)) / np.sqrt((jse**2).sum((0, 1)) + m_tot.var(0, ddof=1) / len(imgs))
    sidak = 1 - (1 - 1e-3) ** (1 / max(n, 1))

    # equal-time error against a converged jaxvpt reference
    ref_estimator = "freeflight" if scene.medium is not None and scene.medium.tracked else "freeflight+equiangular"
    ref_scene = jaxvpt.load_scene(ROOT / "scenes" / f"{args.scene}.toml", spp=args.ref_spp, estimator=ref_estimator,
                                  **kw)
    ref = jaxvpt.render_progressive(ref_scene, key=jax.random.key(4242), progress=True)
    rm, rvar = np.asarray(ref.mean, np.float64), float(np.mean(np.asarray(ref.stderr, np.float64) ** 2))

    def rel_rmse(img):
        return float(np.sqrt(max(np.mean((img - rm) ** 2) - rvar, 0.0)) / rm.mean())

    e_j, e_m = rel_rmse(jm), rel_rmse(mm)
    data = dict(
        scene=args.scene,
        variant=variant,
        note=note,
        paths=paths,
        jaxvpt_s=t_j,
        jaxvpt_times=j_times,
        mitsuba_s=t_m,
        rel_rmse_jaxvpt=e_j,
        rel_rmse_mitsuba=e_m,
        worst_abs_z=float(np.abs(z).max()),
        min_p=float(p.min()),
        sidak=sidak,
        mean_z=float(z.mean()),
        total_z=z_total.tolist(),
        size=args.size,
        spp=args.spp,
        max_depth=args.max_depth,
        estimator=args.estimator,
        n_channels=n,
        mi_passes=args.mi_passes,
        j_repeats=args.j_repeats,
        means=[float(jm.mean()), float(mm.mean()), float(rm.mean())],
        threads=os.cpu_count(),
        jax=jax.__version__,
        mitsuba=mi.__version__,
        commit=head_commit(),
    )
    args.out.mkdir(parents=True, exist_ok=True)
    stem = result_stem(args.scene, args.estimator)
    io.write_json(args.out / f"{stem}.json", data)
    text = write_report(data, args.out / f"{stem}.json")
    print(text)
    try:
        io.write_png(args.out / f"{stem}.png", np.concatenate([jm, mm], axis=1))
    except Exception:  # pragma: no cover - preview only
        pass


def result_stem(scene: str, estimator: str) -> str:
    stem = f"compare_mitsuba_{scene}"
    return stem if estimator == "freeflight+equiangular" else stem + "_" + estimator.replace("+", "_")


def report(d: dict, path: Path) -> str:
    """The study's markdown from its JSON ``d`` (stored at ``path``)."""
    t_j, t_m, e_j, e_m = d["jaxvpt_s"], d["mitsuba_s"], d["rel_rmse_jaxvpt"], d["rel_rmse_mitsuba"]
    eff = (e_m**2 * t_m) / (e_j**2 * t_j)  # efficiency 1 / (MSE t), jaxvpt relative to Mitsuba
    # pixels and image totals, each family at familywise 1e-3 (Sidak)
    total_ok = all(math.erfc(abs(z) / math.sqrt(2)) >= 1 - (1 - 1e-3) ** (1 / 3) for z in d.get("total_z", []))
    agree = d["min_p"] >= d["sidak"] and total_ok
    cmd = (
        f"python experiments/compare_mitsuba.py --scene {d.get('scene', 'cornell_fog')} --size {d['size']} "
        f"--spp {d['spp']} --max-depth {d['max_depth']} --estimator {d['estimator']}"
    )
    md = [
        f"# Does jaxvpt render what Mitsuba 3 renders, and how efficiently? "
        f"({d.get('scene', 'cornell_fog')}, {d['size']}x{d['size']}, {d['spp']} spp, max_depth {d['max_depth']})",
        "",
        f"Command: `{cmd}` (`--report-only` rewrites this file from the JSON); commit {stored_commit(d, path)}; "
        f"{d.get('threads', '?')} CPU threads; jax {d.get('jax', '?')}, mitsuba {d.get('mitsuba', '?')}.",
        "",
    ]
    if d.get("note"):
        md += [f"Note: {d['note']}.", ""]
    md += [
        f"| | jaxvpt {d['estimator']} | Mitsuba 3 {d['variant']} volpath |",
        "|---|---|---|",
        f"| paths/s (M) | {d['paths'] / t_j / 1e6:.3f} | {d['paths'] / t_m / 1e6:.3f} |",
        f"| render time (s) | {t_j:.2f} (median of {d.get('j_repeats', len(d['jaxvpt_times']))}) | {t_m:.2f} "
        f"(sum of {d.get('mi_passes', '?')} passes) |",
        f"| relative RMSE at this spp | {e_j:.4f} | {e_m:.4f} |",
        f"| relative RMSE at equal time (jaxvpt's time) | {e_j:.4f} | {e_m * math.sqrt(t_m / t_j):.4f} |",
        f"| efficiency 1/(MSE t), relative | {eff:.2f} | 1.00 |",
        "",
        f"Per-pixel z-test over {d.get('n_channels', 'all')} pixel channels: worst |z| = {d['worst_abs_z']:.2f}, "
        f"min p = {d['min_p']:.2e} (Sidak threshold {d['sidak']:.2e} at familywise 1e-3): "
        f"{'AGREE' if d['min_p'] >= d['sidak'] else 'DISAGREE'}; mean z = {d['mean_z']:+.3f} "
        "(not a bias test: a pixel's "
        "mean and its estimated error grow together at low spp, which leans the mean z positive; the image total "
        "below is the bias test).",
    ]
    if d.get("total_z"):
        md.append(
            "Image total per channel (r, g, b): z = "
            + ", ".join(f"{z:+.2f}" for z in d["total_z"])
            + f" ({'agree' if total_ok else 'DISAGREE'} at familywise 1e-3 over the 3 channels)."
        )
    if d.get("means"):
        md.append(
            f"Image means: jaxvpt {d['means'][0]:.5f}, Mitsuba {d['means'][1]:.5f}, reference {d['means'][2]:.5f}."
        )
    md += [
        "",
        f"Conclusion: the two renderers {'agree' if agree else 'DISAGREE'} pixel by pixel at this spp, and "
        f"jaxvpt's {d['estimator']} is {eff:.2f}x as efficient as Mitsuba's volpath (error at equal time).",
    ]
    return "\n".join(md) + "\n"


def write_report(d: dict, json_path: Path) -> str:
    from jaxvpt import io

    text = report(d, json_path)
    with io.atomic_path(json_path.with_suffix(".md")) as f:
        Path(f).write_text(text)
    return text


if __name__ == "__main__":
    import jaxvpt

    jaxvpt.enable_compilation_cache()  # keep compiled programs for the next run ($JAXVPT_CACHE_DIR)
    main()
