"""poro_nerfstudio: a nerfstudio method that renders with an optical-porosity model instead of NeRF densities.

The public API, by stage of the data flow (``docs/architecture.md``): the renderer's functions, the fields, the
occupancy grid and marcher, the models and their configs, the dataparsers and the trainer. A name is imported from its
module on first use (PEP 562), so ``import poro_nerfstudio`` stays cheap: it prints nothing, downloads nothing,
touches no GPU and does not import nerfstudio; ``from poro_nerfstudio import PoroNerfactoModelConfig`` imports
nerfstudio, as the model needs it.

Example::

    import torch
    from poro_nerfstudio import weights_from_logits

    weights, transmittance = weights_from_logits(torch.zeros(1, 4))  # rho = 1/2 in each of 4 steps
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    # rendering: packed samples to pixels and losses
    "poro_nerfstudio.rendering.transmittance": ("tau_from_logits", "weights_from_logits", "weights_from_logits_packed"),
    "poro_nerfstudio.rendering.scan": ("exclusive_cumsum_packed",),
    "poro_nerfstudio.rendering.compositing": ("accumulate_along_rays", "composite_rgb", "expected_depth"),
    "poro_nerfstudio.rendering.losses": ("mse_loss", "mle_loss"),
    "poro_nerfstudio.rendering.regularizers": ("distortion_loss_packed",),
    # fields
    "poro_nerfstudio.fields.hash_encoding": ("HashGridEncoding",),
    "poro_nerfstudio.fields.hash_field": ("PoroField",),
    "poro_nerfstudio.fields.voxel_field": ("VoxelField",),
    "poro_nerfstudio.fields.contraction": ("InfNormContraction",),
    # sampling: rays to packed samples
    "poro_nerfstudio.sampling.geometry": ("ray_aabb_intersect",),
    "poro_nerfstudio.sampling.occupancy_grid": ("OccupancyGrid",),
    "poro_nerfstudio.sampling.marching": ("march_rays",),
    "poro_nerfstudio.sampling.sample_selection": ("select_samples", "thin_samples"),
    "poro_nerfstudio.sampling.packed_samples": ("PackedSamples",),
    # models, data and training (these import nerfstudio)
    "poro_nerfstudio.models.poro_nerfacto": ("PoroNerfactoModel",),
    "poro_nerfstudio.models.poro_nerfacto_config": ("PoroNerfactoModelConfig",),
    "poro_nerfstudio.models.poro_plenoxels": ("PoroPlenoxelsModel", "PoroPlenoxelsModelConfig"),
    "poro_nerfstudio.data.dataparsers": ("PoroAutoDataParserConfig", "PoroBlenderDataParserConfig"),
    "poro_nerfstudio.data.datamanager": ("PoroDataManagerConfig",),
    "poro_nerfstudio.engine.trainer": ("PoroTrainerConfig",),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


_MOVED = {
    "activation": "fields.activation", "contraction": "fields.contraction", "hash_layout": "fields.hash_layout",
    "encoding": "fields.hash_encoding", "spherical_harmonics": "fields.spherical_harmonics",
    "trilinear": "fields.trilinear", "total_variation": "fields.total_variation", "field": "fields.hash_field",
    "voxel_field": "fields.voxel_field", "scan": "rendering.scan", "transmittance": "rendering.transmittance",
    "stop_probability": "rendering.stop_probability", "compositing": "rendering.compositing",
    "losses": "rendering.losses", "regularizers": "rendering.regularizers", "normals": "rendering.normals",
    "geometry": "sampling.geometry", "lattice": "sampling.lattice", "coarse_table": "sampling.coarse_table",
    "occupancy": "sampling.occupancy_grid", "occupancy_update": "sampling.occupancy_update",
    "marching": "sampling.marching", "sample_selection": "sampling.sample_selection",
    "packed_samples": "sampling.packed_samples", "data_checks": "data.checks", "datamanager": "data.datamanager",
    "scene": "data.scene", "trainer": "engine.trainer", "checkpoints": "engine.checkpoints",
    "host_memory": "engine.host_memory", "row_adam": "engine.row_adam", "viewer_frame": "viewer.render_thread",
    "viewer_preview": "viewer.preview", "preview_volume": "viewer.bake", "projected_march": "viewer.projected_march",
    "model": "models.poro_nerfacto", "model_config": "models.poro_nerfacto_config",
    "plenoxels_model": "models.poro_plenoxels", "plenoxels_config": "models.poro_plenoxels",
    "diagnostics": "models.diagnostics", "camera_path": "export.camera_path", "level_set": "export.level_set",
    "mesh_silhouette": "export.mesh_silhouette",
}  # fmt: skip
"""The flat modules of versions before the stage subpackages (CHANGELOG.md) -> where they live now. A run's saved
``config.yml`` names its classes by module (``!!python/object:poro_nerfstudio.model_config.PoroNerfactoModelConfig``),
so those names keep importing (:class:`_MovedModules`); ``poro_nerfstudio.data``, once the dataparsers' module, is now
the data stage: its two configs are re-exported there."""


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Import ``poro_nerfstudio.<old name>`` as the module it became (:data:`_MOVED`): the same module object, so an
    old run's config builds today's classes."""

    def find_spec(self, fullname, path=None, target=None):
        prefix, _, old = fullname.partition(".")
        if prefix != "poro_nerfstudio" or old not in _MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        return importlib.import_module(f"poro_nerfstudio.{_MOVED[spec.name.partition('.')[2]]}")

    def exec_module(self, module) -> None:  # already executed under its new name
        pass


if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
    sys.meta_path.append(_MovedModules())  # after the path finders: today's modules are always found first


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'poro_nerfstudio' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list:
    return sorted(set(globals()) | set(__all__))
