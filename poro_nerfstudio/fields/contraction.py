"""mip-NeRF 360's scene contraction in the inf norm, as nerfstudio's ``SceneContraction(order=inf)``, fast on CPU.

.. math::

    f(x) = \\begin{cases} x & \\|x\\|_\\infty < 1 \\\\
    \\big(2 - \\tfrac{1}{\\|x\\|_\\infty}\\big) \\tfrac{x}{\\|x\\|_\\infty} & \\text{otherwise} \\end{cases}

which maps all of space onto the cube ``[-2, 2]^3`` (unbounded scenes' fields, :mod:`poro_nerfstudio.fields.hash_field`).

:class:`InfNormContraction` is nerfstudio's class with one change: the norm is ``x.abs().amax(-1)`` instead of
``torch.linalg.norm(x, ord=inf, dim=-1)``. The two are the same number (a maximum of absolute values is exact), so
the output is bit for bit nerfstudio's (its own class is the reference twin, ``tests/test_contraction.py``), while
on a CPU ``linalg.norm``'s inf norm over a length-3 axis is about 60x slower than ``amax`` (measured in
docs/real_captures.md). NaN propagates as in nerfstudio's (``amax`` keeps NaN).
Gaussians (mip-NeRF's conical frusta) go to nerfstudio's code unchanged; this model never passes them.
"""

from __future__ import annotations

from torch import Tensor

from nerfstudio.field_components.spatial_distortions import SceneContraction


class InfNormContraction(SceneContraction):
    """``SceneContraction(order=float("inf"))`` with a cheaper norm; see the module docstring."""

    def __init__(self) -> None:
        super().__init__(order=float("inf"))

    def forward(self, positions):
        if not isinstance(positions, Tensor):
            return super().forward(positions)
        mag = positions.abs().amax(dim=-1, keepdim=True)
        return positions.where(mag < 1, (2 - (1 / mag)) * (positions / mag))
