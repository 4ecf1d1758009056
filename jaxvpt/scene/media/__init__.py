"""Participating media: what the walk asks of a medium (the medium part of a segment,
distance sampling, transmittance, coefficients) and its phase function."""
