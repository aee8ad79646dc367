"""Sampling: rays to packed samples. Ray/box geometry, the step lattice, the occupancy grid (one estimator object: state, lookups, update), the marcher and the sample selection."""
