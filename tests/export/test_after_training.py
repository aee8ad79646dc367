"""Tier 4, wiring after training: ns-export (pointcloud, poisson, tsdf), ns-render's camera-path modes (spiral,
interpolate, camera-path from this package's path writer), raw float outputs and the level-set mesh command
(poro_nerfstudio.export.level_set), on one short poro-nerfacto run of the bundled scene, and the level-set mesh on one short
poro-plenoxels run. docs/after_training.md has the same commands on the README's full run, with their numbers.

The run is long enough (ITERS steps) for the mic to be opaque where it is, so the exports have a surface to find;
each test names the failure it guards against.
"""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from tests.test_end_to_end import BIN, run

pytestmark = pytest.mark.slow  # every test here trains or starts processes

ITERS = 200  # ~30 s here: test PSNR ~25 dB, enough for an opaque mic; 12 steps (test_end_to_end) leave it hazy
BOX = 1.5  # the Blender scene box, [-1.5, 1.5]^3
# The mic's extent: the 0.5-99.5% range of the point cloud exported from the README's 1000-step run.
MIC_LO, MIC_HI = np.array([-1.21, -0.88, -0.73]), np.array([0.69, 1.06, 1.12])
NEEDS_FFMPEG = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ns-render's path modes need ffmpeg")


def train_bundled(out: Path, method: str, *extra: str) -> Path:
    """ns-train ``method`` on the bundled scene for ITERS steps into ``out``; returns the run's config.yml."""
    run(
        [str(BIN / "ns-train"), method, "--output-dir", str(out), "--experiment-name", "mic", "--timestamp", "run",
         "--max-num-iterations", str(ITERS), "--steps-per-save", str(ITERS), "--vis", "tensorboard", *extra],
        cwd=out,
    )  # fmt: skip
    config = out / "mic" / method / "run" / "config.yml"
    assert config.is_file()
    return config


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One ns-train run on the bundled scene with the default model; returns its config.yml."""
    return train_bundled(tmp_path_factory.mktemp("after"), "poro-nerfacto")


def read_ply(path: Path):
    import open3d as o3d

    return o3d.io.read_point_cloud(str(path)), o3d.io.read_triangle_mesh(str(path))


def video_frames(path: Path) -> int:
    proc = subprocess.run(
        ["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
         "stream=nb_read_frames", "-of", "csv=p=0", str(path)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return int(proc.stdout.strip())


def test_export_pointcloud_with_model_normals(trained: Path):
    # Failed before with AttributeError: 'PoroNerfactoModel' object has no attribute 'renderer_rgb'.
    out = trained.parent / "pointcloud"
    run([str(BIN / "ns-export"), "pointcloud", "--load-config", str(trained), "--output-dir", str(out),
         "--num-points", "5000", "--num-rays-per-batch", "4096"], cwd=trained.parent)  # fmt: skip
    pcd, _ = read_ply(out / "point_cloud.ply")
    points, normals = np.asarray(pcd.points), np.asarray(pcd.normals)
    assert len(points) >= 4000, "5000 asked, a few removed as outliers"
    assert np.abs(points).max() < BOX, "every point on the mic, inside the scene box (alpha > 0.5 keeps only hits)"
    assert pcd.has_normals(), "normals from the model's 'normals' output (the exporter's default)"
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
    assert len(np.unique(normals.round(2), axis=0)) > 100, "normals vary over the surface, not one constant"


def test_export_poisson_mesh(trained: Path):
    # Exited before: "Normal output 'normals' not found in pipeline outputs".
    out = trained.parent / "poisson"
    run([str(BIN / "ns-export"), "poisson", "--load-config", str(trained), "--output-dir", str(out),
         "--num-points", "20000", "--num-rays-per-batch", "4096", "--texture-method", "point_cloud"],
        cwd=trained.parent)  # fmt: skip
    _, mesh = read_ply(out / "poisson_mesh.ply")
    vertices = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000
    assert (np.abs(vertices) < BOX).all(axis=1).mean() > 0.95, "the surface is the mic's, inside the box"


def test_export_tsdf_with_depth_with_background(trained: Path):
    # With the default --depth-output-name depth an empty pixel carves nothing (its expected depth is ~0) and the
    # mesh wraps the unseen space too (half its vertices off the mic on the README's run, docs/after_training.md).
    lo, hi = MIC_LO - 0.1, MIC_HI + 0.1
    out = trained.parent / "tsdf"
    run([str(BIN / "ns-export"), "tsdf", "--load-config", str(trained), "--output-dir", str(out),
         "--resolution", "64", "--downscale-factor", "4", "--texture-method", "tsdf",
         "--depth-output-name", "depth_with_background"],
        cwd=trained.parent)  # fmt: skip
    _, mesh = read_ply(out / "tsdf_mesh.ply")
    vertices = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 500
    near_mic = ((vertices > lo) & (vertices < hi)).all(axis=1).mean()
    assert near_mic > 0.9, f"{near_mic:.2f} of the vertices near the mic; the rest wraps unseen space"


@NEEDS_FFMPEG
def test_render_spiral_writes_a_video(trained: Path):
    # nerfstudio's get_spiral_path failed on the Blender parser's float64 focal lengths (RuntimeError: expected
    # scalar type Float but found Double); poro's parsers hand nerfstudio float32 intrinsics.
    out = trained.parent / "spiral.mp4"
    run([str(BIN / "ns-render"), "spiral", "--load-config", str(trained), "--output-path", str(out),
         "--seconds", "0.5", "--frame-rate", "8"], cwd=trained.parent)  # fmt: skip
    assert video_frames(out) == 4


@NEEDS_FFMPEG
def test_render_interpolate_writes_a_video(trained: Path):
    out = trained.parent / "interpolate.mp4"
    run([str(BIN / "ns-render"), "interpolate", "--load-config", str(trained), "--output-path", str(out),
         "--interpolation-steps", "1", "--pose-source", "eval", "--frame-rate", "8", "--downscale-factor", "2"],
        cwd=trained.parent)  # fmt: skip
    assert video_frames(out) >= 24, "a frame per eval pose"


@NEEDS_FFMPEG
def test_camera_path_writer_then_render_camera_path(trained: Path):
    path = trained.parent / "orbit.json"
    run([str(BIN / "python"), "-m", "poro_nerfstudio.export.camera_path", "--load-config", str(trained), "--output-path",
         str(path), "--kind", "orbit", "--seconds", "1", "--frame-rate", "4"], cwd=trained.parent)  # fmt: skip
    camera_path = json.loads(path.read_text())
    assert len(camera_path["camera_path"]) == 4 and camera_path["render_width"] == 100
    frames = trained.parent / "orbit_frames"
    run([str(BIN / "ns-render"), "camera-path", "--load-config", str(trained), "--camera-path-filename", str(path),
         "--output-path", str(frames), "--output-format", "images", "--image-format", "png",
         "--rendered-output-names", "rgb", "normals"], cwd=trained.parent)  # fmt: skip
    images = sorted(frames.glob("*.png"))
    assert len(images) == 4
    import mediapy

    image = mediapy.read_image(images[0])
    assert image.shape == (100, 200, 3), "rgb and normals side by side"
    rgb = image[:, :100].astype(float)
    assert (rgb < 200).any(axis=-1).mean() > 0.02, "the mic is in view of the orbit, not only the white background"


def test_raw_depth_and_accumulation_are_the_models_floats(trained: Path):
    out = trained.parent / "raw"
    run([str(BIN / "ns-render"), "dataset", "--load-config", str(trained), "--output-path", str(out), "--split",
         "test", "--rendered-output-names", "raw-depth", "raw-accumulation"], cwd=trained.parent)  # fmt: skip
    depth_files = sorted((out / "test" / "raw-depth").glob("*.npy.gz"))
    assert len(depth_files) == 25
    with gzip.open(out / "test" / "raw-depth" / "r_0.npy.gz") as f:
        depth = np.load(f)
    with gzip.open(out / "test" / "raw-accumulation" / "r_0.npy.gz") as f:
        accumulation = np.load(f)
    assert depth.dtype == np.float32 and depth.shape == (100, 100, 1) and accumulation.shape == (100, 100, 1)
    # The same view rendered here, in-process: the files hold the model's own floats (Blender's dataparser scale
    # is 1, so ns-render's division by it changes nothing). Tolerance: the same float32 computation, chunked alike.
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(trained, test_mode="test")
    camera = pipeline.datamanager.eval_dataset.cameras[0:1]
    with torch.no_grad():
        outputs = pipeline.model.get_outputs_for_camera(camera)
    np.testing.assert_allclose(accumulation, outputs["accumulation"].numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(depth, outputs["depth"].numpy(), rtol=0, atol=1e-4)
    opaque = accumulation[..., 0] > 0.5
    assert opaque.mean() > 0.02 and (depth[opaque] > 2.0).all(), "cameras are ~4 units out; the mic is near 0"


def test_level_set_mesh_command_on_the_trained_run(trained: Path):
    # python -m poro_nerfstudio.export.level_set: the rho = 0.5 mesh lies on the mic, is coloured by the colour head, and its
    # silhouette from a test camera overlaps the ground truth's alpha > 0.5 (200 steps: a rough mic, not a precise one).
    import trimesh
    from nerfstudio.utils.eval_utils import eval_setup

    from poro_nerfstudio.export.mesh_silhouette import camera_silhouette, silhouette_iou

    out = trained.parent / "level_set"
    run([str(BIN / "python"), "-m", "poro_nerfstudio.export.level_set", "--load-config", str(trained), "--output-dir",
         str(out), "--resolution", "96"], cwd=trained.parent)  # fmt: skip
    mesh = trimesh.load(out / "level_set_mesh.ply", process=False)
    assert len(mesh.faces) > 1000
    near_mic = ((mesh.vertices > MIC_LO - 0.1) & (mesh.vertices < MIC_HI + 0.1)).all(axis=1).mean()
    assert near_mic > 0.9, f"{near_mic:.2f} of the vertices near the mic"
    colours = mesh.visual.vertex_colors[:, :3]
    assert len(np.unique(colours // 16, axis=0)) > 10, "colours from the colour head, not one constant"
    _, pipeline, _, _ = eval_setup(trained, test_mode="test")
    dataset = pipeline.datamanager.eval_dataset
    from PIL import Image

    alpha = np.asarray(Image.open(dataset.image_filenames[0]).convert("RGBA"))[..., 3] / 255.0
    silhouette, target = camera_silhouette(mesh, dataset.cameras, 0), torch.from_numpy(alpha > 0.5)
    # The rho = 0.5 surface lies inside the object (on the README's run it covers 32% of this view's silhouette,
    # all of it on the object: docs/after_training.md), so the check is that the mesh projects onto the object; a
    # camera convention or an offset wrong in the mesh or the rasteriser puts its pixels off it.
    on_object = float((silhouette & target).sum() / silhouette.sum().clamp(min=1))
    assert silhouette.sum() > 50 and on_object > 0.9, f"{on_object:.2f} of the mesh's pixels on the object"
    assert silhouette_iou(silhouette, target) > 0.1


def test_level_set_command_refuses_a_bad_level(trained: Path):
    proc = subprocess.run([str(BIN / "python"), "-m", "poro_nerfstudio.export.level_set", "--load-config", str(trained),
                           "--level", "1.5"], capture_output=True, text=True, cwd=trained.parent)  # fmt: skip
    assert proc.returncode != 0 and "level must be in (0, 1)" in proc.stderr


@pytest.fixture(scope="module")
def plenoxels_trained(tmp_path_factory) -> Path:
    """One ns-train poro-plenoxels run on the bundled scene, long enough for an opaque mic; returns its config.yml."""
    return train_bundled(tmp_path_factory.mktemp("after_plenoxels"), "poro-plenoxels",
                         "--pipeline.model.grid-resolutions", "33", "65", "--pipeline.model.grow-steps", "60")


def test_level_set_mesh_command_on_a_plenoxels_run(plenoxels_trained: Path):
    # The same command on the voxel field (trilinear rho, SH colours): the mesh lies on the mic and projects onto the
    # object in a test view. A field read in the wrong frame (the grid's [0, 1] coordinates instead of the world's)
    # puts it elsewhere. Level 0.1: after ITERS steps the voxel field is above rho = 0.5 at 0.007% of a 96^3 grid's
    # vertices (a 420-face mesh) and above 0.1 at 0.36%; the grids sharpen later than the hash grid does.
    import trimesh
    from nerfstudio.utils.eval_utils import eval_setup
    from PIL import Image

    from poro_nerfstudio.export.mesh_silhouette import camera_silhouette

    out = plenoxels_trained.parent / "level_set"
    run([str(BIN / "python"), "-m", "poro_nerfstudio.export.level_set", "--load-config", str(plenoxels_trained),
         "--output-dir", str(out), "--resolution", "96", "--level", "0.1"], cwd=plenoxels_trained.parent)  # fmt: skip
    mesh = trimesh.load(out / "level_set_mesh.ply", process=False)
    assert len(mesh.faces) > 1000
    near_mic = ((mesh.vertices > MIC_LO - 0.1) & (mesh.vertices < MIC_HI + 0.1)).all(axis=1).mean()
    assert near_mic > 0.9, f"{near_mic:.2f} of the vertices near the mic"
    assert len(np.unique(mesh.visual.vertex_colors[:, :3] // 16, axis=0)) > 10, "colours from the SH grid"
    _, pipeline, _, _ = eval_setup(plenoxels_trained, test_mode="test")
    dataset = pipeline.datamanager.eval_dataset
    alpha = np.asarray(Image.open(dataset.image_filenames[0]).convert("RGBA"))[..., 3] / 255.0
    silhouette = camera_silhouette(mesh, dataset.cameras, 0)
    on_object = float((silhouette & torch.from_numpy(alpha > 0.5)).sum() / silhouette.sum().clamp(min=1))
    assert silhouette.sum() > 50 and on_object > 0.9, f"{on_object:.2f} of the mesh's pixels on the object"
