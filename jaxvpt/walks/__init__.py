"""The path walks that run the bounce: a fixed-length scan, a walk that compacts ended
paths away, and path thinning; :func:`trace` picks the one the scene's structure needs."""

from .tracing import trace

__all__ = ["trace"]
