"""Fields: what the scene is at a point. Hash-grid and voxel fields of porosity logits and colour, their encoders and interpolation, the contraction of unbounded space."""
