"""The native engine: the round loop as fused, compiled (Numba) passes over groups of points."""
