"""``reconstruct``: fit a density grid (and optionally its albedo and g) to images from
several views, stepping :class:`.solver.DensityAdam` from the host.

Each iteration renders every view twice (:func:`.objective.view_terms`, one compiled
program for all views: a camera is a value) with the views spread over the local devices,
sums their losses and gradients, and updates (a second, small program).  Progress, the
callback and Ctrl-C act between iterations; an interrupted fit returns its last grid.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ...scene.media import grid
from ..checks import check_mask, load_target, relative_weights
from ..params import FitError
from . import objective, replicas
from .result import VolumeFit
from .solver import DensityAdam
from .views import load_views, view_cameras


class VolumeConfig(eqx.Module):
    """The fit's render settings: ``spp`` of the differentiated render, ``weight_spp`` of the
    independent render that weights its derivative (None: 4x ``spp``; the derivative costs
    about 3.3 renders, so 4x the weighting paths cost 1.9x the time and cut the gradient's
    variance about 5x on the test scene), Russian roulette after ``rr_depth`` bounces (0: off;
    it keeps depth 64 affordable and is unbiased), ``max_depth`` (None: the scene's, which
    should be the targets'), ``checkpoint``: the derivative recomputes each bounce instead of
    storing it (a 64x64 view at 4 spp, depth 64: XLA plans 55 MB instead of 265, and it runs
    11% faster, ``experiments/results/grid_cost.md``); ``replicas``: independent fits (each its
    own keys) whose mean is returned, their spread giving its Monte Carlo error bars
    (:mod:`.replicas`)."""

    spp: int = 4
    weight_spp: Optional[int] = None
    rr_depth: int = 3
    max_depth: Optional[int] = None
    relative_floor: float = 0.1  # the residuals' weights' floor, relative to a view's mean (objective.py)
    checkpoint: bool = True
    replicas: int = 1

    def __check_init__(self):
        for k in ("spp", "weight_spp", "rr_depth", "max_depth", "replicas"):
            v = getattr(self, k)
            positive = k in ("spp", "replicas")
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < (1 if positive else 0)):
                raise ValueError(f"VolumeConfig: {k} = {v!r} must be a {'positive' if positive else 'non-negative'} "
                                 "integer")

    @property
    def weighting_spp(self) -> int:
        return self.weight_spp or 4 * self.spp


@eqx.filter_jit
def _view(scene, theta, camera, target, weight, key, weight_spp):
    return objective.view_terms(scene, theta, camera, target, weight, key, weight_spp)


@eqx.filter_jit
def _update(solver, theta, state, loss, grad):
    theta, state = solver.step(theta, state, loss, grad)
    return theta, state, solver.terminate(state)


def check_volume_params(params) -> tuple:
    params = (params,) if isinstance(params, str) else tuple(params)
    bad = [p for p in params if p not in objective.VOLUME_PARAMS]
    if bad or not params or len(set(params)) != len(params):
        raise FitError(f"params = {params!r}: a density-grid fit takes any of {', '.join(objective.VOLUME_PARAMS)} "
                       "(sigma_t is held: the density scales it)")
    return params


def prepare(scene, targets, views, params, config, mask):
    """The checked inputs: ``(fit scene, targets (n, h, w, 3), weights (n, h, w, 3), cameras, where)``."""
    if scene.medium is None or not scene.medium.tracked:
        raise FitError("a density fit needs a scene whose [medium] has a density grid (medium.density = FILE.npy); "
                       "its grid is the start and sets the grid's shape")
    if isinstance(targets, (str, Path)) or (hasattr(targets, "shape") and np.ndim(targets) == 3):
        targets = [targets]  # (one image)
    targets = list(targets)
    if isinstance(views, (str, bytes)) or hasattr(views, "__fspath__"):
        views = load_views(views)
    if views is None or len(views) != len(targets):
        raise FitError(f"{len(targets)} target image(s) but {0 if views is None else len(views)} view(s): give one "
                       "view (eye, look_at) per target, in the same order")
    loaded = [load_target(t, scene) for t in targets]
    shapes = {t.shape for t, _ in loaded}
    if len(shapes) > 1:
        raise FitError(f"the target images have different sizes {sorted(shapes)}; render every view at one size")
    imgs = np.stack([t for t, _ in loaded])
    h, w = imgs.shape[1:3]
    m = np.broadcast_to(check_mask(mask, imgs.shape[1:]), imgs.shape[1:])
    if m.sum() <= 0 or any(float((t * m).sum()) <= 0 for t in imgs):
        raise FitError("a target is black where the mask selects pixels: check its exposure and the light")
    weights = np.stack([relative_weights(t, m, config.relative_floor)[0] ** 2 for t in imgs]) / (len(imgs) * m.sum())
    fit_scene = scene.replace(width=w, height=h, spp=config.spp, rr_depth=config.rr_depth,
                              max_depth=config.max_depth, checkpoint=config.checkpoint)
    med = dataclasses.replace(fit_scene.medium, gradients="reverse")
    if "g" in params and med.g is None:
        med = dataclasses.replace(med, g=jnp.zeros((), med.sigma_t.dtype))
    fit_scene = dataclasses.replace(fit_scene, medium=med)
    cams = view_cameras(scene, views, w, h)
    return fit_scene, imgs, weights.astype(np.float32), cams, [where for _, where in loaded]


def reconstruct(scene, targets, views, *, params: Sequence[str] = ("density",), solver: Optional[DensityAdam] = None,
                config: Optional[VolumeConfig] = None, key: Optional[jax.Array] = None, mask=None,
                callback: Optional[Callable[[dict], None]] = None, status: Optional[Callable[[str], None]] = None,
                progress: bool = False) -> VolumeFit:
    """Fit ``scene``'s density grid so that its renders from ``views`` match ``targets``
    (see :func:`jaxvpt.fit`, which calls this where ``views`` are given).  ``callback(info)``
    after every iteration, with ``iteration`` (counted through the replicas), ``replica``,
    ``loss``, ``prior`` (the smoothness term), ``time`` and ``values`` (the current grid and
    other fitted values, NumPy).  With ``config.replicas`` > 1 the fit runs that many times
    with independent keys and returns their mean and its error (:mod:`.replicas`)."""
    t0 = time.perf_counter()
    solver, config = solver or DensityAdam(), config or VolumeConfig()
    params = check_volume_params(params)
    fit_scene, imgs, weight, cams, _ = prepare(scene, targets, views, params, config, mask)
    key = jax.random.key(0x5EED) if key is None else key
    devices = jax.local_devices()
    placed = [jax.device_put((c, jnp.asarray(t), jnp.asarray(wv)), devices[i % len(devices)])
              for i, (c, t, wv) in enumerate(zip(cams, imgs, weight))]
    hist = {"loss": [], "prior": [], "time": [], "replica": []}
    run = dict(t0=t0, hist=hist, bar=None, compile_s=None, interrupted=False, devices=devices, placed=placed,
               callback=callback, status=status, progress=progress, total=solver.max_steps * config.replicas,
               sizes=(imgs.shape[2], imgs.shape[1], len(cams)))
    fits = []  # the replicas' last parameters, a partial one (interrupted) last
    try:
        for r in range(config.replicas):
            if status and config.replicas > 1:
                status(f"replica {r + 1} of {config.replicas}")
            run["replica"] = r
            fits.append(_one_fit(solver, fit_scene, params, config, replicas.replica_key(key, r), run))
            if run["interrupted"]:
                break
    except KeyboardInterrupt:  # (between replicas)
        run["interrupted"] = True
    finally:
        if run["bar"] is not None:
            run["bar"].close()
    if not hist["loss"]:
        raise KeyboardInterrupt  # interrupted before the first iterate: nothing to return
    complete = len(fits) - run.get("partial", 0)
    done = fits[:max(complete, 1)]  # (the mean of the whole replicas; the first one's last grid if none is)
    vals = [jax.device_get(solver.postprocess(fit_scene.medium, th)) for th in done]
    mean, stderr = replicas.combine([{k: np.asarray(v) for k, v in d.items()} for d in vals])
    return VolumeFit(values=mean, params=params, history=hist, iterations=len(hist["loss"]),
                     interrupted=run["interrupted"], compile_s=run["compile_s"], total_s=time.perf_counter() - t0,
                     views=len(cams), replicas=len(done), stderr=stderr)


def _one_fit(solver, fit_scene, params, config, key, run) -> dict:
    """One replica: the stages of coarse to fine from ``fit_scene``'s grid; its last parameters
    (at the full grid's shape, also when interrupted)."""
    theta = objective.start(fit_scene.medium, params)
    shapes = solver.stages(fit_scene.medium.density.shape) if "density" in params else [None]
    run["theta"] = theta
    try:
        for k, (shape, steps) in enumerate(zip(shapes, solver.stage_steps(len(shapes)))):
            if steps == 0:
                continue
            if shape is not None:  # (coarse to fine: the last stage's grid resampled at this one's voxel centres)
                theta = _resampled(theta, shape)
                fit_scene = dataclasses.replace(fit_scene, medium=dataclasses.replace(
                    fit_scene.medium, density=jnp.exp(theta["density"])))
            if run["status"] and run["replica"] == 0:
                w, h, n = run["sizes"]
                what = "" if shape is None or len(shapes) == 1 else f", grid {'x'.join(map(str, shape))}"
                run["status"](f"compiling the fit's view program ({w}x{h}, {config.spp} + {config.weighting_spp} "
                              f"spp, max_depth {fit_scene.max_depth}, {n} views on {min(len(run['devices']), n)} "
                              f"device(s){what}; once per size and settings)")
            theta = _stage(dataclasses.replace(solver, max_steps=steps, coarse_levels=0), fit_scene, theta, config,
                           key if k == 0 else jax.random.fold_in(key, 1_000_003 + k), run)
    except KeyboardInterrupt:
        run["interrupted"], run["partial"] = True, 1
    theta = run["theta"]
    if shapes[-1] is not None and theta["density"].shape != shapes[-1]:  # (interrupted in a coarse stage)
        theta = _resampled(theta, shapes[-1])
    return theta


def _resampled(theta: dict, shape: tuple) -> dict:
    rho = grid.resample(jnp.exp(theta["density"]), shape)
    return {**theta, "density": jnp.log(jnp.maximum(rho, np.exp(objective.LOG_DENSITY_MIN)))}


def _stage(solver, scene, theta, config, key, run) -> dict:
    """One grid size's iterations (``solver.max_steps``); ``run`` holds what the stages share
    (history, progress bar, callback) and, after every step, the last ``theta``."""
    devices, placed, hist = run["devices"], run["placed"], run["hist"]
    state = solver.init(theta)
    for i in range(solver.max_steps):
        step_key = jax.random.fold_in(key, i)
        terms = [_view(scene, jax.device_put(theta, devices[v % len(devices)]), *placed[v],
                       jax.random.fold_in(step_key, v), config.weighting_spp) for v in range(len(placed))]
        home = devices[0]
        loss = sum(jax.device_put(t[0], home) for t in terms)
        grad = jax.tree.map(lambda *g: sum(g), *[jax.device_put(t[1], home) for t in terms])
        theta, state, done = _update(solver, theta, state, loss, grad)
        run["theta"] = theta
        loss, prior = float(state.loss), float(state.prior)
        if run["compile_s"] is None:
            run["compile_s"] = time.perf_counter() - run["t0"]
            if run["status"]:
                run["status"]("fitting")
            if run["progress"]:
                from tqdm.auto import tqdm

                run["bar"] = tqdm(total=run["total"], unit="it", leave=False)
        for k, v in (("loss", loss), ("prior", prior), ("time", time.perf_counter() - run["t0"]),
                     ("replica", run["replica"])):
            hist[k].append(v)
        if run["bar"] is not None:
            run["bar"].update(1)
            run["bar"].set_postfix_str(f"loss {loss:.4g}", refresh=False)
        if run["callback"] is not None:
            vals = jax.device_get(solver.postprocess(scene.medium, theta))
            run["callback"](dict(iteration=len(hist["loss"]), loss=loss, prior=prior, time=hist["time"][-1],
                                 replica=run["replica"], values={k: np.asarray(v) for k, v in vals.items()}))
        if bool(done):
            break
    return theta
