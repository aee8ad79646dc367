"""A batch of packed samples (nerfacc's layout: sorted by ray) with the rays they lie on: what the model's steps pass on.

:meth:`poro_nerfstudio.models.poro_nerfacto.PoroNerfactoModel.get_outputs` marches, thins and selects samples; each step takes and
returns a :class:`PackedSamples`, so that the per-sample tensors stay aligned (one mask or index selects them all).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional, Union

import torch
from torch import Tensor

from poro_nerfstudio.rendering.scan import PackedLayout

if TYPE_CHECKING:
    from poro_nerfstudio.sampling.sample_selection import Kept


class PackedSamples:
    """Packed samples of a batch of rays, sorted by ray (nerfacc's layout), and the rays they lie on.

    ``t_mids`` are the sample points' distances along their rays (by default the midpoints of ``[t_starts, t_ends]``;
    a thinned run keeps its representative's midpoint), ``deltas`` the step lengths the renderer integrates with.
    ``marched_ray_indices`` are those of every marched sample, before thinning and termination (for diagnostics).
    """

    def __init__(self, rays_o: Tensor, rays_d: Tensor, ray_indices: Tensor, t_starts: Tensor, t_ends: Tensor,
                 deltas: Tensor, t_mids: Optional[Tensor] = None, marched_ray_indices: Optional[Tensor] = None) -> None:
        self.rays_o, self.rays_d = rays_o, rays_d
        self.ray_indices, self.t_starts, self.t_ends, self.deltas = ray_indices, t_starts, t_ends, deltas
        self.t_mids = (t_starts + t_ends) / 2 if t_mids is None else t_mids
        self.marched_ray_indices = ray_indices if marched_ray_indices is None else marched_ray_indices
        self._positions: Optional[Tensor] = None
        self.layout: Optional[PackedLayout] = None
        """The scan layout of ``ray_indices`` when a selection built it (``subset`` of a :class:`Kept`), else None."""

    @property
    def positions(self) -> Tensor:
        """``o + t_mid d`` per sample (computed on first use: the marched samples of a thinned batch never need it)."""
        if self._positions is None:
            with torch.no_grad():
                self._positions = self.rays_o[self.ray_indices] + self.rays_d[self.ray_indices] * self.t_mids[:, None]
        return self._positions

    @property
    def num_rays(self) -> int:
        return self.rays_o.shape[0]

    @property
    def num_marched(self) -> int:
        return self.marched_ray_indices.shape[0]

    def subset(self, keep: Union[None, Tensor, "Kept"]) -> "PackedSamples":
        """The samples where ``keep`` (a bool mask) is True; all of them for None; those of a
        :class:`~poro_nerfstudio.sampling.sample_selection.Kept` (its indices and layout: no host sync). A mask
        becomes indices once (one host sync), then every per-sample tensor is gathered with them (a mask per tensor
        would sync each)."""
        if keep is None:
            return self
        index = torch.nonzero(keep)[:, 0] if isinstance(keep, Tensor) else keep.indices
        out = PackedSamples.__new__(PackedSamples)
        out.rays_o, out.rays_d, out.marched_ray_indices = self.rays_o, self.rays_d, self.marched_ray_indices
        out.layout = None if isinstance(keep, Tensor) else keep.layout
        for name in ("ray_indices", "t_starts", "t_ends", "deltas", "t_mids"):
            setattr(out, name, getattr(self, name).index_select(0, index))
        out._positions = None if self._positions is None else self._positions.index_select(0, index)
        return out
