"""``FitConfig``: how a fit renders and weights, in one immutable object.

The defaults are the settings that finish a default fit soonest from process
start, compilation included (``experiments/results/fit_settings.md``): one
program, equiangular NEE with a frozen mixture proposal, no path thinning, no
roulette.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from .problem import Proposal

RENDER_SETTINGS = ("spp", "max_depth", "thin_depth", "thin_levels", "sampler", "rr_depth", "chunk")  # and estimator


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Settings of a fit's renders and residual.

    ``spp``: samples per pixel of one render (each iteration renders two,
    and more pairs where one pair's step is too noisy); ``max_depth``: deep
    enough that the truncation bias is far below the error bars (24:
    ``docs/fitting.md``); ``estimator``: the renders' estimator (see
    ``docs/rendering.md``), ``"auto"``: ``equiangular``, or ``freeflight``
    where the start's optical depth along the camera's central ray is at least
    ``dense_depth`` (there the equiangular sample along the ray carries less);
    ``thin_depth``, ``thin_levels``: path thinning (``docs/rendering.md``);
    ``sampler``: ``"stratified"`` makes each
    render's samples of a pixel a Latin hypercube (the two renders of a step
    stay independent), ``"independent"``; ``chunk``: paths
    per chunk (None: the scene's).  ``rr_depth``: Russian roulette after this many
    vertices, its ended paths compacted away (:mod:`jaxvpt.walks.compacted`; 0: off).  ``relative_floor``:
    residuals are divided by
    the local target brightness plus this fraction of the mean (so dark
    pixels do not dominate before the noise is measured).  ``proposal``: the free-flight
    proposal (:class:`.problem.Proposal`).  ``presearch``: ``sigma_t`` scales
    tried at the start's albedo before the first step (``()``: none).
    ``no_fog_depth``: below this optical depth across the fog box the fit
    warns that the target shows little fog.
    ``max_steps``, ``max_steps_g``: the fit's iterations at most where ``max_steps`` is
    not given, without and with ``g`` among the fitted values (a step tells less about
    ``g``: from a 2x-off start 48 of 48 fits of g reached the default tolerance, at a median
    of 74 and at most 159 iterations: ``experiments/results/fit_bias_hg_32.md``).
    ``albedo_clip``: a start's
    albedo is clipped into ``[albedo_clip, 1 - albedo_clip]``.  ``misfit_radius``,
    ``misfit_z``: the goodness of fit compares the residual with its box average over
    ``(2 misfit_radius + 1)^2`` pixels (:mod:`.goodness`) and warns where it exceeds 1 by
    more than ``misfit_z`` of its standard deviations.
    """

    spp: int = 4
    max_depth: int = 24
    estimator: str = "auto"
    dense_depth: float = 6.0
    thin_depth: int = 0
    thin_levels: int = 0
    sampler: str = "independent"
    rr_depth: int = 0
    chunk: Optional[int] = None
    relative_floor: float = 0.1
    proposal: Proposal = Proposal()
    presearch: tuple = ()
    no_fog_depth: float = 0.2
    max_steps: int = 128
    max_steps_g: int = 512
    albedo_clip: float = 1e-3
    misfit_radius: int = 2
    misfit_z: float = 5.0

    def steps(self, params) -> int:
        """The iterations at most of a fit of ``params`` (see ``max_steps``)."""
        return self.max_steps_g if "g" in params else self.max_steps

    def replace(self, **changes) -> "FitConfig":
        return dataclasses.replace(self, **changes)

    def render_settings(self, estimator: str) -> dict:
        """The fit's render settings as scene settings (:mod:`jaxvpt.scene.settings`; None
        keeps the scene's), with ``estimator`` for ``"auto"``."""
        return {name: getattr(self, name) for name in RENDER_SETTINGS} | {"estimator": estimator}
