"""Rendering: packed samples to pixels and losses. Log-space transmittance and weights, compositing, the MSE and MLE losses, regularisers, normals."""
