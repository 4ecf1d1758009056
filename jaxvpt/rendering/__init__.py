"""From paths to pixels: the accumulation over chunks and devices, and the public render
functions (images, standard errors, one-pass derivatives, depth images, progressive)."""

from .depths import render_depths
from .derivatives import Derivatives, render_derivatives
from .images import RenderStats, render, render_allocated, render_stats
from .progressive import render_progressive

__all__ = ["Derivatives", "RenderStats", "render", "render_allocated", "render_depths", "render_derivatives",
           "render_progressive", "render_stats"]
