"""Tier 4, wiring: importing the package and each of its math modules prints nothing and stays light.

STYLE.md: importing the package prints nothing, touches no GPU and downloads nothing. The math modules must also
not pull in nerfstudio or nerfacc (seconds of import time, and nerfstudio prints warnings of its own), so that the
renderer, encoder, field, grid and losses can be used, tested and benchmarked without them.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

LIGHT_MODULES = (
    "poro_nerfstudio",
    "rendering.scan",
    "rendering.transmittance",
    "rendering.compositing",
    "fields.hash_layout",
    "fields.hash_encoding",
    "fields.spherical_harmonics",
    "fields.activation",
    "fields.hash_field",
    "sampling.geometry",
    "sampling.occupancy_grid",
    "sampling.occupancy_update",
    "sampling.marching",
    "rendering.losses",
    "export.level_set",
    "export.mesh_silhouette",
    "rendering.stop_probability",
    "models.diagnostics",
    "fields.trilinear",
    "fields.total_variation",
    "engine.row_adam",
    "fields.voxel_field",
    "viewer.projected_march",
    "viewer.bake",
)


@pytest.mark.parametrize("module", LIGHT_MODULES)
@pytest.mark.slow
def test_import_is_silent_and_light(module: str):
    name = module if module == "poro_nerfstudio" else f"poro_nerfstudio.{module}"
    code = (
        f"import sys, torch, {name}; "
        "assert 'nerfstudio' not in sys.modules and 'nerfacc' not in sys.modules, 'heavy import'; "
        "assert not torch.cuda.is_initialized(), 'touched the GPU'"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "" and out.stderr == ""


SOURCES = sorted(p for d in ("poro_nerfstudio", "benchmarks", "tools", "tests")
                 for p in (pathlib.Path(__file__).resolve().parents[1] / d).rglob("*.py"))  # fmt: skip


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(p.parents[1])))
def test_source_has_no_escape_that_eats_a_backslash(path: pathlib.Path):
    """A docstring with LaTeX must be raw: in a plain one ``\\text`` becomes a tab and ``\\frac`` a form feed
    (silently), and ``\\o`` is an invalid escape (a warning now, an error in later Pythons)."""
    import warnings

    source = path.read_text()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        compile(source, str(path), "exec")
    control = [c for c in "\t\f\v" if c in source]
    assert not control, f"{path}: holds {control} (a backslash escape in a string that should be raw?)"
