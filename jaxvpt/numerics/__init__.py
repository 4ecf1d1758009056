"""Numerical building blocks: three-vectors, counter-based random numbers, vectorised
trigonometry, compute-once stages and loops that narrow as lanes finish."""
