r"""A mesh of a trained field's porosity level set, :math:`\rho(x) = \ell` (default 0.5), by marching cubes.

.. math::

    S_\ell = \{x \in B : \rho(x) = \ell\}, \qquad \rho = \sigma(a), \quad\text{so}\quad \rho = \ell
    \iff a = \log\frac{\ell}{1 - \ell}

``rho`` is the occupied fraction of a reference step ``delta0`` (``docs/design.md`` §1), so at ``ell = 0.5`` a ray
crossing the surface loses half its light per ``delta0``: a natural surface for this model. Run on a trained run::

    python -m poro_nerfstudio.export.level_set --load-config outputs/.../config.yml --output-dir exports/level_set

Steps (:func:`extract_level_set`, :func:`vertex_colours`):

1. ``rho`` on a regular grid of ``resolution^3`` vertices spanning the box ``B`` (cell centres are not used: the
   grid's corner vertices lie on the box's faces), evaluated in chunks of x-slabs under ``no_grad``. ``B`` is
   ``model.field.aabb``: the scene box for bounded scenes, and for unbounded scenes the focus region (the box the
   field's contraction leaves as it is); the contracted space outside it is not meshed.
2. The grid is padded with one layer of ``rho = 0`` on every side, so the surface closes where the object meets the
   box (the closing vertices are clipped onto the box's faces): the mesh is watertight (trimesh's ``is_watertight``)
   whenever marching cubes' own output is.
3. scikit-image's ``marching_cubes`` at ``level``, with ``gradient_direction="ascent"`` (rho grows inwards), so each
   face winds counter-clockwise seen from outside: the mesh's volume is positive and face normals point outwards.
4. Vertex colours from the colour head at each vertex, seen along the reversed outward vertex normal
   (``d = -n``: a camera looking straight at the surface), with the mean appearance code (the field's rule for
   novel views): ``c = sigmoid(u(x, -n))``. The normal is trimesh's vertex normal (a weighted mean of the adjacent
   faces').

Where it breaks: the mesh resolves nothing finer than one grid cell (``|B| / (resolution - 1)``; at 256 on the
Blender box, 3 / 255 = 0.012 units, ~1.2 ``delta0``); a level with no crossing (``rho`` everywhere above or below
it, e.g. an untrained run at 0.5) raises ``ValueError`` with the range found. Memory: the grid is float32,
``4 resolution^3`` bytes (67 MB at 256), plus marching cubes' output. Time on the 2-core CPU: see
``docs/after_training.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Tuple

import numpy as np
import torch
import tyro
from jaxtyping import Float
from torch import Tensor

RhoFn = Callable[[Float[Tensor, "n 3"]], Float[Tensor, "n"]]
DEFAULT_CHUNK = 1 << 18  # points per field call: ~50 MB of hash-grid activations, a few hundred ms on this CPU
MESH_FILENAME = "level_set_mesh.ply"


def check_level(level: float) -> None:
    """``level`` must be in (0, 1): rho is a sigmoid, so 0 and 1 are never reached and nothing is outside."""
    if not (isinstance(level, (int, float)) and 0.0 < float(level) < 1.0):
        raise ValueError(f"level must be in (0, 1) (rho = sigmoid(a) is in that range), got {level!r}; "
                         "pass e.g. --level 0.5.")


def grid_points(aabb: Float[Tensor, "2 3"], resolution: int) -> Tuple[Tensor, Tensor, Tensor]:
    """The grid's coordinates along x, y and z: ``resolution`` evenly spaced values from ``aabb[0]`` to ``aabb[1]``."""
    lo, hi = aabb[0].double(), aabb[1].double()
    return tuple(torch.linspace(float(lo[k]), float(hi[k]), resolution, dtype=torch.float64) for k in range(3))


@torch.no_grad()
def sample_grid(rho_fn: RhoFn, aabb: Float[Tensor, "2 3"], resolution: int, chunk: int = DEFAULT_CHUNK,
                device: torch.device | str = "cpu") -> np.ndarray:  # fmt: skip
    """``rho`` at the ``resolution^3`` grid vertices over ``aabb``, as a float32 array ``[x, y, z]`` (ij indexing);
    ``rho_fn`` is called on ``device`` with at most ``max(chunk, resolution^2)`` points at a time.

    Example: ``aabb = [[-1]*3, [1]*3]``, ``resolution = 3`` evaluates the 27 points with coordinates in
    {-1, 0, 1}; ``out[1, 1, 1]`` is ``rho`` at the origin.
    """
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2 grid vertices per axis, got {resolution}; pass e.g. 256.")
    xs, ys, zs = grid_points(aabb, resolution)
    yz = torch.stack(torch.meshgrid(ys, zs, indexing="ij"), dim=-1).reshape(-1, 2).float()
    out = np.empty((resolution, resolution, resolution), dtype=np.float32)
    slabs = max(1, chunk // (resolution * resolution))
    for start in range(0, resolution, slabs):
        x = xs[start : start + slabs].float()
        points = torch.cat([x.repeat_interleave(yz.shape[0])[:, None], yz.repeat(len(x), 1)], dim=-1)
        rho = rho_fn(points.to(device)).float().cpu()
        out[start : start + len(x)] = rho.reshape(len(x), resolution, resolution).numpy()
    return out


def extract_level_set(rho_fn: RhoFn, aabb: Float[Tensor, "2 3"], resolution: int = 256, level: float = 0.5,
                      chunk: int = DEFAULT_CHUNK, device: torch.device | str = "cpu"):  # fmt: skip
    """The mesh of ``rho = level`` over ``aabb`` (steps 1-3 of the module doc), as a ``trimesh.Trimesh`` in world
    coordinates, without colours. Raises ``ValueError`` when ``rho`` does not cross ``level`` on the grid."""
    import trimesh
    from skimage.measure import marching_cubes

    check_level(level)
    rho = sample_grid(rho_fn, aabb, resolution, chunk, device)
    lo, hi = float(rho.min()), float(rho.max())
    if not lo < level < hi:
        raise ValueError(f"no surface at rho = {level}: rho on the {resolution}^3 grid is in [{lo:.4g}, {hi:.4g}]. "
                         "The run may be untrained or empty there; pass a --level inside that range.")
    spacing = ((aabb[1] - aabb[0]).double() / (resolution - 1)).numpy()
    padded = np.pad(rho, 1, mode="constant", constant_values=0.0)
    verts, faces, _, _ = marching_cubes(padded, level=level, spacing=tuple(spacing), gradient_direction="ascent")
    verts = verts - spacing + aabb[0].double().numpy()  # the pad shifts indices by one cell
    # Crossings into the pad fall half a cell outside the box; clip them onto its face (the topology is unchanged).
    verts = np.clip(verts, aabb[0].double().numpy(), aabb[1].double().numpy())
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)


@torch.no_grad()
def vertex_colours(field, vertices: Float[Tensor, "n 3"], normals: Float[Tensor, "n 3"], chunk: int = DEFAULT_CHUNK
                   ) -> Float[Tensor, "n 3"]:  # fmt: skip
    """``sigmoid(u(x, -n))`` at each vertex (step 4 of the module doc), in [0, 1]. ``field`` needs
    ``logits_and_features`` and ``colour_logits`` (:class:`poro_nerfstudio.fields.hash_field.PoroField`); ``normals`` unit."""
    out = []
    for start in range(0, vertices.shape[0], chunk):
        device = field.aabb.device
        x, n = vertices[start : start + chunk].float().to(device), normals[start : start + chunk].float().to(device)
        _, features = field.logits_and_features(x)
        out.append(torch.sigmoid(field.colour_logits(features, -n)).cpu())
    return torch.cat(out) if out else torch.zeros(0, 3)


def field_of(model) -> "torch.nn.Module":
    """The model's field, checked for what the export reads: ``rho``, ``logits_and_features``, ``colour_logits`` and
    the ``aabb`` buffer (poro-nerfacto's :class:`~poro_nerfstudio.fields.hash_field.PoroField`, poro-plenoxels'
    :class:`~poro_nerfstudio.fields.voxel_field.VoxelField`)."""
    field = getattr(model, "field", None)
    needs = ("rho", "logits_and_features", "colour_logits", "aabb")
    if field is None or not all(hasattr(field, name) for name in needs):
        raise TypeError(f"{type(model).__name__} has no porosity field with {', '.join(needs)}; the level-set mesh "
                        "is for poro-nerfacto and poro-plenoxels runs (pass a config.yml of one).")
    return field


def level_set_mesh(model, resolution: int = 256, level: float = 0.5, chunk: int = DEFAULT_CHUNK):
    """A trained model's coloured level-set mesh (``trimesh.Trimesh`` with uint8 RGBA vertex colours)."""
    field = field_of(model)
    field.eval()
    mesh = extract_level_set(field.rho, field.aabb.detach().cpu(), resolution, level, chunk, field.aabb.device)
    normals = torch.tensor(np.array(mesh.vertex_normals))  # copies: trimesh's arrays are read-only views
    colours = vertex_colours(field, torch.tensor(np.array(mesh.vertices)), normals, chunk)
    rgba = np.concatenate([colours.numpy(), np.ones((len(colours), 1), np.float32)], axis=1)
    mesh.visual.vertex_colors = np.round(rgba * 255).astype(np.uint8)
    return mesh


@dataclass
class ExportLevelSet:
    """Export the rho = level surface of a poro-nerfacto or poro-plenoxels run as a coloured .ply mesh (marching cubes,
    CPU)."""

    load_config: Path
    """The run's config.yml (as for ns-export)."""
    output_dir: Path = Path("exports/level_set")
    """Folder for level_set_mesh.ply (created)."""
    resolution: int = 256
    """Grid vertices per axis over the box (bounded scenes) or the focus region (unbounded)."""
    level: float = 0.5
    """The porosity of the surface, in (0, 1)."""
    chunk: int = DEFAULT_CHUNK
    """Points per field evaluation (memory against speed)."""

    def main(self) -> Path:
        check_level(self.level)
        if self.resolution < 2 or self.chunk < 1:
            raise ValueError(f"--resolution must be >= 2 and --chunk >= 1; got {self.resolution} and {self.chunk}.")
        if not Path(self.load_config).is_file():
            raise ValueError(f"--load-config {self.load_config} is not a file; pass a run's config.yml.")
        from nerfstudio.utils.eval_utils import eval_setup

        _, pipeline, _, _ = eval_setup(Path(self.load_config), test_mode="inference")
        mesh = level_set_mesh(pipeline.model, self.resolution, self.level, self.chunk)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        path = self.output_dir / MESH_FILENAME
        mesh.export(path)
        closed = "watertight" if mesh.is_watertight else "not watertight"
        print(f"Wrote {len(mesh.faces)} faces, {len(mesh.vertices)} vertices ({closed}) to {path}")
        return path


def entrypoint() -> None:
    tyro.cli(ExportLevelSet).main()


if __name__ == "__main__":
    entrypoint()
