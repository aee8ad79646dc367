"""Trial (fourteenth session, dropped): the level-set mesh as the viewer's moving preview, ray-cast with Embree.

For each run: the exact 200 px frame of test camera 0, then the coloured ``rho = level`` mesh of
``poro_nerfstudio.export.level_set`` (256^3 grid) ray-cast through the same pixels with open3d's ``RaycastingScene``
(Embree, CPU; vertex colours interpolated barycentrically, white where no face is hit), and the mesh frame's PSNR
against the exact frame. Images go to ``--out-dir``. Results: ``docs/after_training.md``, Viewer.

    python tools/after_training/mesh_preview_trial.py --out-dir /tmp/mesh_preview \\
        mic=outputs/mic/poro-nerfacto/main/config.yml lego=/tmp/runs/lego_200__... horns=/tmp/runs/horns__...

A ``NAME=PATH`` is an ns-train config.yml or a benchmark-harness run folder.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.bench_render import frame_camera, load, render  # noqa: E402
from benchmarks.runs import load_trained  # noqa: E402
from poro_nerfstudio.export.level_set import level_set_mesh  # noqa: E402


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10 * np.log10(((a - b) ** 2).mean()))


def main() -> None:
    import open3d as o3d
    from PIL import Image

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="NAME=PATH (config.yml or harness run folder)")
    parser.add_argument("--out-dir", type=Path, required=True)
    parser.add_argument("--levels", type=float, nargs="+", default=[0.5, 0.2])
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for item in args.runs:
        name, path = item.split("=", 1)
        pipe = load(Path(path)) if path.endswith(".yml") else load_trained(Path(path))[0]
        model = pipe.model
        camera = frame_camera(pipe, 0, 200)
        exact = render(model, camera)["rgb"].numpy()
        Image.fromarray((exact * 255).astype(np.uint8)).save(args.out_dir / f"{name}_exact.png")
        bundle = camera.generate_rays(camera_indices=0)
        rays = torch.cat([bundle.origins.reshape(-1, 3), bundle.directions.reshape(-1, 3)], 1).numpy()
        rays = o3d.core.Tensor(rays.astype(np.float32))
        for level in args.levels:
            t0 = time.perf_counter()
            mesh = level_set_mesh(model, resolution=256, level=level)
            build = time.perf_counter() - t0
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))  # fmt: skip
            colours = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float32) / 255
            faces = np.asarray(mesh.faces)
            t0 = time.perf_counter()
            hits = scene.cast_rays(rays, nthreads=2)
            cast = time.perf_counter() - t0
            hit = np.isfinite(hits["t_hit"].numpy())
            uv = hits["primitive_uvs"].numpy()
            corners = faces[np.where(hit, hits["primitive_ids"].numpy(), 0)]
            w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
            image = np.where(hit[:, None], (colours[corners] * w[:, :, None]).sum(1), 1.0).reshape(exact.shape)
            Image.fromarray((image * 255).astype(np.uint8)).save(args.out_dir / f"{name}_mesh{level}.png")
            print(f"{name} level {level}: mesh {build:.1f} s, {len(faces)} faces; ray cast {cast * 1e3:.1f} ms; "
                  f"PSNR against the exact frame {psnr(image, exact):.2f} dB", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
