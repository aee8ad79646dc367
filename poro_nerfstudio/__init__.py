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


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'poro_nerfstudio' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list:
    return sorted(set(globals()) | set(__all__))
