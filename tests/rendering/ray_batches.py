"""Helpers shared by test_transmittance.py, test_scan.py and test_compositing.py: tolerances and ray builders.

Tolerances used more than once, each with its reason:

- ``EXACT64``: two float64 evaluations of the same log-space sums in a different order or with ``-expm1`` vs
  ``1 - exp``: a few ulps (1.1e-16) per term, times ``S <= ~100`` in ``exp(-S)`` -> ~1e-14 relative; rtol 1e-12
  keeps two orders of headroom, atol 1e-15 covers weights that are ~0.
- ``LITERAL64``: float64 log space vs the literal float64 ``cumprod(1 - rho)``. ``1 - rho`` loses ``1.1e-16 /
  (1 - rho)`` relative; the tests keep logits <= 8 there (``1 - rho >= 3.4e-4``), so each factor is good
  to 3.3e-13 and a 64-sample product to 2.1e-11: rtol 1e-10. Weights that the cumprod drives to ~0 agree to
  atol 1e-12.
- ``F32``: float32 result vs float64 truth. float32 rounds to 6e-8 relative; ``T = exp(-S)`` turns an absolute
  error ``6e-8 * S`` of ``S`` into that relative error of ``T``, and ``S`` matters only up to ~17 (``T > 4e-8``):
  atol 2e-6 on values in [0, 1].
"""

from __future__ import annotations

import torch
from nerfstudio.cameras.rays import Frustums, RaySamples

EXACT64 = dict(rtol=1e-12, atol=1e-15)
LITERAL64 = dict(rtol=1e-10, atol=1e-12)
F32 = dict(rtol=0.0, atol=2e-6)
F64 = torch.float64


def random_packed(counts, seed, dtype=F64, scale=3.0):
    g = torch.Generator().manual_seed(seed)
    ray_indices = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts, dtype=torch.long))
    logits = (torch.randn(ray_indices.numel(), generator=g, dtype=F64) * scale).to(dtype)
    return logits, ray_indices


def ray_samples(deltas):
    """A nerfstudio RaySamples whose only meaningful field is ``deltas`` ([num_rays, num_samples])."""
    shape = deltas.shape
    ends = torch.cumsum(deltas, -1)[..., None]
    frustums = Frustums(
        origins=torch.zeros(*shape, 3, dtype=deltas.dtype),
        directions=torch.ones(*shape, 3, dtype=deltas.dtype),
        starts=ends - deltas[..., None],
        ends=ends,
        pixel_area=torch.ones(*shape, 1, dtype=deltas.dtype),
    )
    return RaySamples(frustums=frustums, deltas=deltas[..., None])
