r"""The hash grid by definition: level resolutions, the table layout, the hash, and the literal reference encoding.

A point ``x`` in ``[0, 1]^3`` is encoded, at each of ``L`` levels, by trilinear interpolation of ``F`` learnt features
stored at the vertices of a cubic lattice of resolution ``N_l``; the ``L`` results are concatenated:

.. math::

    N_l = \lfloor N_{min}\, b^{\,l} \rfloor, \qquad b = \exp\Big(\frac{\ln N_{max} - \ln N_{min}}{L - 1}\Big)

    \mathbf{s} = N_l\, \mathbf{x}, \qquad \mathbf{v} = \min(\lfloor \mathbf{s} \rfloor, N_l - 1), \qquad
    \mathbf{f} = \mathbf{s} - \mathbf{v} \in [0, 1]^3

    \mathrm{enc}_l(\mathbf{x}) = \sum_{\mathbf{c} \in \{0, 1\}^3}
        \Big(\prod_{d} f_d^{\,c_d} (1 - f_d)^{1 - c_d}\Big)\,
        \theta\big[o_l + h_l(\mathbf{v} + \mathbf{c})\big]

The lattice vertex ``(i, j, k)``, ``0 <= i, j, k <= N_l``, is row ``o_l + h_l(i, j, k)`` of one table ``theta``
(``[total_rows, F]``). A level whose ``(N_l + 1)^3`` vertices fit in ``T = 2^log2_hashmap_size`` rows is indexed
densely, one row per vertex, as tiny-cuda-nn does; the finer levels hash into ``T`` rows with instant-ngp's hash:

.. math::

    h_l(i, j, k) = i + (N_l + 1)\, j + (N_l + 1)^2\, k                   \quad \text{(dense)}

    h_l(i, j, k) = (i \cdot 1 \oplus j \cdot 2654435761 \oplus k \cdot 805459861) \bmod T
        \quad \text{(hashed)}

The products are taken modulo ``2^32`` in instant-ngp (uint32); as ``T`` divides ``2^32`` the result modulo ``T`` is
the same as with exact integers, which is what the reference below uses.

Conventions (and how they differ from the two implementations nerfacto can use):

- Domain: positions in ``[0, 1]^3``, as nerfstudio's fields pass them after normalising by the scene box (or
  ``(contract(x) + 2) / 4``). Positions outside are clamped onto the cube (the encoding is extended as a constant
  along the normal of each face); nerfstudio's torch ``HashEncoding`` hashes the out-of-range lattice instead, so
  the two agree only inside. A NaN coordinate gives NaN features at that point (its rows are read from vertex 0, so
  nothing reads out of bounds); in the backward pass a NaN feature poisons the rows it touched, as in any gather.
- Corners: vertices sit at integer multiples of ``1 / N_l``; ``x = 0`` and ``x = 1`` are vertices (``x = 1`` is
  interpolated in the last cell, ``v = N_l - 1``, ``f = 1``). This is nerfstudio's torch ``HashEncoding``
  (``scaled = x * N_l``, corners ``floor`` and ``ceil``) and gives the same values for ``x`` in ``[0, 1]^3`` given the
  same table and level layout. tiny-cuda-nn instead uses ``s = x (b^l N_min - 1) + 0.5``: its lattice is shifted by
  half a cell, so ``x = 0`` is a cell centre (an average of eight rows), not a vertex. ``tests/test_encoding.py``
  shows both.
- Resolutions: ``floor`` of the float64 value with a ``1e-9`` relative guard, so that the last level is exactly
  ``max_res``. nerfstudio computes the same product in float32 and gets ``2047`` instead of ``2048`` for its
  default ``max_res = 2048`` (the other fifteen levels agree).
- Layout: hashed levels come first in the table, at offsets ``0, T, 2T, ...`` (so an offset is a multiple of ``T``
  and is OR-ed into the hash), then the dense levels. ``dense_levels=False`` hashes every level at ``o_l = l T``,
  which is exactly nerfstudio's torch ``HashEncoding`` layout (``hash_offset = levels * hash_table_size``).

Worked example: ``HashGridEncoding()`` (16 levels, ``T = 2^19``, ``N = 16 .. 2048``) has resolutions
``16, 22, 30, 42, 58, 80, ..., 1482, 2048``; the first five levels are dense (``17^3 = 4913`` up to
``59^3 = 205379`` rows, since ``81^3 = 531441 > 2^19``), the other eleven hashed: ``11 * 2^19 + 331757 = 6098925``
rows of 2 features, against nerfstudio's ``16 * 2^19 = 8388608``.

Contract: :func:`hash_grid_layout` (and :class:`HashGridLayout`) is the static description that the fast path
(:mod:`poro_nerfstudio.fields.hash_encoding`, as :func:`layout_tensors`) and :func:`reference_hash_encoding` share;
:func:`reference_grid_index` and :func:`reference_hash_encoding` evaluate the formulas above literally, in Python,
for tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
from jaxtyping import Float
from torch import Tensor

PRIMES: Tuple[int, int, int] = (1, 2654435761, 805459861)
"""instant-ngp's spatial-hash primes, one per axis (tiny-cuda-nn and nerfstudio use the same)."""

_RESOLUTION_GUARD = 1e-9  # relative; lifts float64 round-off (127.99999999999997) back to the exact integer level


@dataclass(frozen=True)
class HashGridLayout:
    """Where each level lives in the table: its resolution, first row, and whether it is hashed.

    Plain Python numbers, so that the layout is a static description shared by the fast path and the reference.
    """

    resolutions: Tuple[int, ...]
    """Lattice resolution ``N_l`` per level: vertices ``0 .. N_l`` per axis, cells of side ``1 / N_l``."""
    offsets: Tuple[int, ...]
    """First table row ``o_l`` of each level."""
    hashed: Tuple[bool, ...]
    """True where the level hashes into ``hashmap_size`` rows, False where it has one row per vertex."""
    hashmap_size: int
    """``T = 2^log2_hashmap_size``: the rows of a hashed level, the most rows any level may take."""

    @property
    def num_levels(self) -> int:
        return len(self.resolutions)

    def level_rows(self, level: int) -> int:
        """Rows used by one level: ``T`` if hashed, else ``(N_l + 1)^3``."""
        return self.hashmap_size if self.hashed[level] else (self.resolutions[level] + 1) ** 3

    @property
    def total_rows(self) -> int:
        return max(self.offsets[level] + self.level_rows(level) for level in range(self.num_levels))


def level_resolutions(num_levels: int, min_res: int, max_res: int) -> List[int]:
    """Geometric level resolutions ``floor(min_res * b^l)``, ``b = (max_res / min_res)^(1 / (num_levels - 1))``.

    Example: ``level_resolutions(16, 16, 2048)`` is ``[16, 22, 30, 42, 58, 80, 111, 153, 212, 294, 406, 561, 776,
    1072, 1482, 2048]``.
    """
    if num_levels == 1:
        return [min_res]
    growth = math.exp((math.log(max_res) - math.log(min_res)) / (num_levels - 1))
    return [math.floor(min_res * growth**level * (1.0 + _RESOLUTION_GUARD)) for level in range(num_levels)]


def hash_grid_layout(
    num_levels: int, log2_hashmap_size: int, min_res: int, max_res: int, dense_levels: bool = True
) -> HashGridLayout:
    """The table layout: dense where ``(N_l + 1)^3 <= T`` (if ``dense_levels``), hashed levels first."""
    resolutions = level_resolutions(num_levels, min_res, max_res)
    size = 2**log2_hashmap_size
    hashed = [not (dense_levels and (res + 1) ** 3 <= size) for res in resolutions]
    offsets = [0] * num_levels
    row = 0
    for level in [lv for lv in range(num_levels) if hashed[lv]] + [lv for lv in range(num_levels) if not hashed[lv]]:
        offsets[level] = row
        row += size if hashed[level] else (resolutions[level] + 1) ** 3
    return HashGridLayout(tuple(resolutions), tuple(offsets), tuple(hashed), size)


def _multipliers(layout: HashGridLayout) -> List[List[int]]:
    """Per level and axis: the dense stride ``(N_l + 1)^d`` or the prime reduced modulo ``T``."""
    return [
        [p % layout.hashmap_size for p in PRIMES] if hashed else [1, res + 1, (res + 1) ** 2]
        for res, hashed in zip(layout.resolutions, layout.hashed)
    ]


_CORNER_BITS = [[(corner >> (2 - d)) & 1 for d in range(3)] for corner in range(8)]  # corner c = 4 c_x + 2 c_y + c_z


def layout_tensors(layout: HashGridLayout, device: Optional[torch.device] = None) -> Tuple[Tensor, ...]:
    """Per-level int64 tensors: resolutions ``[L]``, multipliers ``[L, 3]``, offsets ``[L]``, corner deltas ``[L, 8]``.

    A multiplier is the dense stride ``(N_l + 1)^d`` or, on a hashed level, the prime reduced modulo ``T`` (the same
    residues, smaller products). A corner delta is the row step from vertex ``v`` to corner ``v + c`` on a dense
    level (unused when hashed). Example: a dense level of ``N = 16`` has multipliers ``[1, 17, 289]`` and corner
    deltas ``[0, 289, 17, 306, 1, 290, 18, 307]``.
    """
    multipliers = _multipliers(layout)
    deltas = [[sum(b * m for b, m in zip(bits, mult)) for bits in _CORNER_BITS] for mult in multipliers]
    return tuple(
        torch.tensor(values, dtype=torch.int64, device=device)
        for values in (layout.resolutions, multipliers, layout.offsets, deltas)
    )



# ----------------------------------------------------------------------------------------------------------------
# Reference: a deliberately slow loop, per point, per level, per corner.
# ----------------------------------------------------------------------------------------------------------------


def reference_grid_index(vertex: Tuple[int, int, int], resolution: int, hashed: bool, hashmap_size: int) -> int:
    """Row of lattice vertex ``(i, j, k)`` within its level, with exact Python integers (no wrap-around tricks)."""
    i, j, k = vertex
    if hashed:
        return ((i * PRIMES[0]) ^ (j * PRIMES[1]) ^ (k * PRIMES[2])) % hashmap_size
    return i + (resolution + 1) * j + (resolution + 1) ** 2 * k


def reference_hash_encoding(
    in_tensor: Float[Tensor, "*bs 3"], table: Float[Tensor, "total_rows features"], layout: HashGridLayout
) -> Float[Tensor, "*bs out_dim"]:
    """The encoding by the literal formula: per point, per level, per corner, in Python. Slow; for tests.

    Rows and weights come from plain Python arithmetic (float64 positions, exact integers); the table is then
    read with one gather, so that autograd's backward through it stays cheap. Computes in the dtype of ``table``
    (pass float64 for exact comparisons); differentiable with respect to ``table`` only.
    """
    flat = in_tensor.reshape(-1, 3).detach().to(torch.float64).clamp(0.0, 1.0).cpu().tolist()
    rows, weights = [], []
    for x in flat:
        for level, res in enumerate(layout.resolutions):
            s = [c * res for c in x]
            v = [min(math.floor(c), res - 1) for c in s]
            f = [c - vc for c, vc in zip(s, v)]
            for corner in range(8):
                bits = [(corner >> (2 - d)) & 1 for d in range(3)]
                weight = 1.0
                for d in range(3):
                    weight *= f[d] if bits[d] else 1.0 - f[d]
                vertex = (v[0] + bits[0], v[1] + bits[1], v[2] + bits[2])
                index = reference_grid_index(vertex, res, layout.hashed[level], layout.hashmap_size)
                rows.append(layout.offsets[level] + index)
                weights.append(weight)
    shape = (len(flat), layout.num_levels, 8)
    rows_t = torch.tensor(rows, dtype=torch.int64, device=table.device).view(shape)
    weights_t = torch.tensor(weights, dtype=torch.float64, device=table.device).view(shape).to(table.dtype)
    out = (table[rows_t] * weights_t.unsqueeze(-1)).sum(dim=-2)  # [n, levels, features]
    return out.reshape(*in_tensor.shape[:-1], layout.num_levels * table.shape[1])
