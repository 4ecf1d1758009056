"""From paths to pixels: the accumulation over chunks and devices, and the public render
functions (images, standard errors, one-pass derivatives, depth images, progressive)."""

from .depths import render_depths
from .images import Derivatives, RenderStats, render, render_allocated, render_derivatives, render_stats
from .progressive import render_progressive

__all__ = ["Derivatives", "RenderStats", "render", "render_allocated", "render_depths", "render_derivatives",
           "render_progressive", "render_stats"]
