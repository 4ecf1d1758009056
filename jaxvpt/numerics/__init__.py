"""Numerical building blocks: three-vectors, counter-based random numbers, vectorised
trigonometry and compute-once stages."""
