r"""Real spherical harmonics of unit directions, bands ``l = 0 .. degree - 1`` (the colour head's view encoding).

For a unit direction ``d = (x, y, z) = (sin t cos p, sin t sin p, cos t)`` the real, orthonormal spherical
harmonics are, for ``l >= 0`` and ``-l <= m <= l``:

.. math::

    Y_{l m}(d) = \begin{cases}
        \sqrt{2}\, K_l^{m}\, P_l^{m}(z)\, \cos(m p)            & m > 0 \\
        K_l^{0}\, P_l^{0}(z)                                       & m = 0 \\
        \sqrt{2}\, K_l^{|m|}\, P_l^{|m|}(z)\, \sin(|m| p)      & m < 0
    \end{cases}
    \qquad K_l^m = \sqrt{\frac{2l + 1}{4 \pi} \frac{(l - m)!}{(l + m)!}}

with ``P_l^m`` the associated Legendre functions *without* the Condon-Shortley phase ``(-1)^m``, so that
``Y_{1,-1} = c y``, ``Y_{1,0} = c z``, ``Y_{1,1} = c x`` with ``c = sqrt(3 / (4 pi)) = 0.4886...``, all positive.
On the sphere they are orthonormal: ``integral Y_{lm} Y_{l'm'} dS = delta_{ll'} delta_{mm'}``. Component ``l^2 + l + m``
of the output is ``Y_{lm}``; ``degree`` bands give ``degree^2`` components (``degree = 4``: 16, as nerfstudio's
``SHEncoding(levels=4)``).

Conventions against what nerfacto uses:

- nerfstudio's ``components_from_spherical_harmonics(levels, d)`` has the same polynomials, order and signs: given the
  same unit ``d`` it returns the same numbers (in float32 whatever the input dtype).
- nerfstudio's torch ``SHEncoding`` path, as called by ``NerfactoField``, is fed ``(d + 1) / 2`` (the input
  convention of tiny-cuda-nn, which maps it back to ``d`` inside); its polynomials expect ``d``, so that path
  evaluates them off the sphere. This function takes ``d`` itself.
- tiny-cuda-nn's ``SphericalHarmonics`` keeps the Condon-Shortley phase: its components with odd ``m`` have the
  opposite sign. Any learnt linear head absorbs the sign; the span is the same.

Worked example: ``d = (0, 0, 1)`` gives ``Y_00 = 0.2820948``, ``Y_10 = 0.4886025``, ``Y_20 = 0.6307831``
(``= 0.9461747 - 0.3153916``), ``Y_30 = 0.7463527``, ``Y_40 = 0.8462844``, and zero for every ``m != 0``: on the pole
only the zonal harmonics survive, each equal to ``sqrt((2l + 1) / (4 pi))``.

Where it breaks:

- The closed forms use ``x^2 + y^2 + z^2 = 1`` (e.g. ``Y_20 = 0.946 z^2 - 0.315``): for a non-unit direction the
  result is not the harmonic of ``d / |d|``. Not checked (a reduction per call); nerfstudio's ray directions are
  unit.
- Low-precision inputs are evaluated in their dtype: the band-4 terms (``35 z^4 - 30 z^2 + 3``) cancel, and the
  worst absolute errors over 20k random directions are 6e-7 (float32), 5e-3 (float16) and 4e-2 (bfloat16).
- Polynomials: smooth, and differentiable everywhere (also off the sphere).
"""

from __future__ import annotations

import math
from typing import List

import torch
from jaxtyping import Float
from torch import Tensor

MAX_DEGREE = 5
"""Bands ``l = 0 .. 4``: the closed forms below stop there (as nerfstudio's and tiny-cuda-nn's go up to 8 bands)."""


def _check(directions: Tensor, degree: int) -> None:
    if isinstance(degree, bool) or not isinstance(degree, int) or not 1 <= degree <= MAX_DEGREE:
        raise ValueError(
            f"degree must be an integer in [1, {MAX_DEGREE}] (the number of bands; degree**2 components); "
            f"got {degree!r}"
        )
    if directions.shape[-1] != 3:
        raise ValueError(f"directions must have shape [..., 3] (unit vectors); got {tuple(directions.shape)}")
    if not directions.is_floating_point():
        raise TypeError(f"directions must be a floating-point tensor; got {directions.dtype}")


def spherical_harmonics(directions: Float[Tensor, "*bs 3"], degree: int) -> Float[Tensor, "*bs num_components"]:
    """Real spherical harmonics ``Y_{lm}(d)``, bands ``l < degree``: ``degree**2`` components, in the input dtype.

    ``directions`` must be unit vectors (see the module notes); component ``l^2 + l + m`` is ``Y_{lm}``.
    """
    _check(directions, degree)
    x, y, z = directions.unbind(-1)
    out: List[Tensor] = [torch.full_like(x, 0.28209479177387814)]  # 1 / (2 sqrt(pi))
    if degree > 1:
        out += [0.4886025119029199 * y, 0.4886025119029199 * z, 0.4886025119029199 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            1.0925484305920792 * x * y,
            1.0925484305920792 * y * z,
            0.9461746957575601 * zz - 0.31539156525251999,
            1.0925484305920792 * x * z,
            0.5462742152960396 * (xx - yy),
        ]
    if degree > 3:
        out += [
            0.5900435899266435 * y * (3 * xx - yy),
            2.890611442640554 * x * y * z,
            0.4570457994644658 * y * (5 * zz - 1),
            0.3731763325901154 * z * (5 * zz - 3),
            0.4570457994644658 * x * (5 * zz - 1),
            1.445305721320277 * z * (xx - yy),
            0.5900435899266435 * x * (xx - 3 * yy),
        ]
    if degree > 4:
        out += [
            2.5033429417967046 * x * y * (xx - yy),
            1.7701307697799304 * y * z * (3 * xx - yy),
            0.9461746957575601 * x * y * (7 * zz - 1),
            0.6690465435572892 * y * z * (7 * zz - 3),
            0.10578554691520431 * (35 * zz * zz - 30 * zz + 3),
            0.6690465435572892 * x * z * (7 * zz - 3),
            0.47308734787878004 * (xx - yy) * (7 * zz - 1),
            1.7701307697799304 * x * z * (xx - 3 * yy),
            0.6258357354491761 * (xx * (xx - 3 * yy) - yy * (3 * xx - yy)),
        ]
    return torch.stack(out, dim=-1)


def reference_spherical_harmonics(
    directions: Float[Tensor, "*bs 3"], degree: int
) -> Float[Tensor, "*bs num_components"]:
    """The same harmonics by the textbook definition (module docstring), with a Legendre recurrence. Slow; tests.

    Independent of the closed forms above: the associated Legendre functions come from the standard recurrence
    ``P_m^m = (2m - 1)!! (1 - z^2)^(m/2)``, ``P_{m+1}^m = (2m + 1) z P_m^m``,
    ``(l - m) P_l^m = (2l - 1) z P_{l-1}^m - (l + m - 1) P_{l-2}^m``, and the azimuth from ``atan2(y, x)``.
    """
    _check(directions, degree)
    x, y, z = directions.unbind(-1)
    azimuth = torch.atan2(y, x)
    sin_polar = torch.sqrt(torch.clamp(1 - z * z, min=0.0))
    legendre = {}
    for m in range(degree):
        legendre[(m, m)] = math.prod(range(1, 2 * m, 2)) * sin_polar**m  # (2m - 1)!!, 1 for m = 0
        if m + 1 < degree:
            legendre[(m + 1, m)] = (2 * m + 1) * z * legendre[(m, m)]
        for band in range(m + 2, degree):
            legendre[(band, m)] = (
                (2 * band - 1) * z * legendre[(band - 1, m)] - (band + m - 1) * legendre[(band - 2, m)]
            ) / (band - m)
    out = []
    for band in range(degree):
        for m in range(-band, band + 1):
            ratio = math.factorial(band - abs(m)) / math.factorial(band + abs(m))
            k = math.sqrt((2 * band + 1) / (4 * math.pi) * ratio)
            if m > 0:
                out.append(math.sqrt(2) * k * legendre[(band, m)] * torch.cos(m * azimuth))
            elif m < 0:
                out.append(math.sqrt(2) * k * legendre[(band, -m)] * torch.sin(-m * azimuth))
            else:
                out.append(k * legendre[(band, 0)] * torch.ones_like(z))
    return torch.stack(out, dim=-1)
