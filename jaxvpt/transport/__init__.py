"""Light transport at one vertex: warps and their pdfs, the BSDF, MIS, next-event
estimation, equiangular in-scattering, one ``bounce`` and the one-pass derivatives."""
