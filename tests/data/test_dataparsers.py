"""``ns-train poro-nerfacto --data DIR`` reads Blender, nerfstudio and COLMAP folders without a dataparser subcommand.

Each test writes a tiny scene of its layout (8 views of a textured sphere seen from a ring of cameras, 24x18 px),
then runs the real ``ns-train`` for a few steps in a subprocess and checks which parser the saved config resolved to
and that a checkpoint was written. Detection itself (:func:`poro_nerfstudio.data.dataparsers.detect_layout`) is also tested on
folders that hold no known layout, which must fail before any training with a message naming what was looked for.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from poro_nerfstudio.data.dataparsers import COLMAP_MODEL_DIRS, PoroAutoDataParserConfig, detect_layout

BIN = Path(sys.executable).parent
W, H, N_VIEWS = 24, 18, 8
FOCAL = 20.0


def ring_poses(n: int, radius: float = 3.0, height: float = 0.5) -> list[np.ndarray]:
    """OpenGL camera-to-world matrices on a ring around the origin, each looking at the origin."""
    poses = []
    for i in range(n):
        angle = 2 * math.pi * i / n
        eye = np.array([radius * math.cos(angle), radius * math.sin(angle), height])
        back = eye / np.linalg.norm(eye)  # OpenGL: the camera looks down -z, so +z points away from the target
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, back, eye
        poses.append(c2w)
    return poses


def write_image(path: Path, seed: int, alpha: bool = False) -> None:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(H, W, 4 if alpha else 3), dtype=np.uint8)
    if alpha:
        rgb[..., 3] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)


def make_blender(root: Path) -> Path:
    poses = ring_poses(N_VIEWS)
    for split in ("train", "val", "test"):
        frames = []
        for i, c2w in enumerate(poses):
            write_image(root / split / f"r_{i}.png", seed=i, alpha=True)
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
        meta = {"camera_angle_x": 2 * math.atan(W / (2 * FOCAL)), "frames": frames}
        (root / f"transforms_{split}.json").write_text(json.dumps(meta))
    return root


def make_nerfstudio(root: Path) -> Path:
    frames = []
    for i, c2w in enumerate(ring_poses(N_VIEWS)):
        write_image(root / "images" / f"frame_{i:05d}.png", seed=i)
        frames.append({"file_path": f"images/frame_{i:05d}.png", "transform_matrix": c2w.tolist()})
    meta = {"camera_model": "OPENCV", "w": W, "h": H, "fl_x": FOCAL, "fl_y": FOCAL, "cx": W / 2, "cy": H / 2,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}  # fmt: skip
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """COLMAP's (w, x, y, z) of a rotation matrix (scipy returns x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return np.array([w, x, y, z])


def make_colmap(root: Path, model_dir: str = "sparse/0") -> Path:
    """A COLMAP text model (cameras.txt, images.txt, points3D.txt): world-to-camera poses in OpenCV axes."""
    model = root / model_dir
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(f"1 PINHOLE {W} {H} {FOCAL} {FOCAL} {W / 2} {H / 2}\n")
    lines = []
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes -> OpenCV's
    for i, c2w in enumerate(ring_poses(N_VIEWS)):
        write_image(root / "images" / f"img_{i:03d}.png", seed=i)
        w2c = np.linalg.inv(c2w @ flip)
        q, t = rotation_to_quaternion(w2c[:3, :3]), w2c[:3, 3]
        lines.append(f"{i + 1} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 img_{i:03d}.png\n\n")
    (model / "images.txt").write_text("".join(lines))
    rng = np.random.default_rng(0)
    points = "".join(f"{k + 1} {' '.join(map(str, rng.uniform(-0.5, 0.5, 3)))} 128 128 128 0.1\n" for k in range(20))
    (model / "points3D.txt").write_text(points)
    return root


def train(data: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = [
        str(BIN / "ns-train"), "poro-nerfacto", "--data", str(data),
        "--output-dir", str(out), "--experiment-name", "scene", "--timestamp", "run",
        "--max-num-iterations", "3", "--steps-per-save", "2", "--vis", "tensorboard",
        "--pipeline.datamanager.train-num-rays-per-batch", "256", "--pipeline.model.grid-resolution", "16",
        "--pipeline.model.num-levels", "4", "--pipeline.model.log2-hashmap-size", "12",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run(cmd, cwd=out, capture_output=True, text=True, timeout=600, env=env)


@pytest.mark.parametrize(
    "make, parser",
    [(make_blender, "PoroBlenderDataParserConfig"), (make_nerfstudio, "NerfstudioDataParserConfig"),
     (make_colmap, "ColmapDataParserConfig")],  # fmt: skip
    ids=["blender", "nerfstudio", "colmap"],
)
@pytest.mark.slow
def test_ns_train_detects_layout(tmp_path, make, parser):
    data = make(tmp_path / "data")
    out = tmp_path / "out"
    out.mkdir()
    proc = train(data, out)
    assert proc.returncode == 0, f"ns-train exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    run_dir = out / "scene" / "poro-nerfacto" / "run"
    assert list((run_dir / "nerfstudio_models").glob("step-*.ckpt")), "training must write a checkpoint"
    resolved = PoroAutoDataParserConfig(data=data).resolved()
    assert type(resolved).__name__ == parser


@pytest.mark.parametrize("model_dir", COLMAP_MODEL_DIRS)
def test_detect_colmap_model_folders(tmp_path, model_dir):
    data = make_colmap(tmp_path, model_dir)
    assert detect_layout(data) == ("colmap", Path(model_dir))


def test_ns_process_data_folder_reads_its_transforms(tmp_path):
    """ns-process-data writes transforms.json and colmap/sparse/0: its transforms win, as in nerfstudio."""
    data = make_colmap(make_nerfstudio(tmp_path), "colmap/sparse/0")
    assert detect_layout(data) == ("nerfstudio", data)


def test_transforms_file_is_nerfstudio(tmp_path):
    data = make_nerfstudio(tmp_path)
    assert detect_layout(data / "transforms.json") == ("nerfstudio", data / "transforms.json")


def test_unknown_folder_names_what_was_looked_for(tmp_path):
    (tmp_path / "photos").mkdir()
    write_image(tmp_path / "photos" / "a.png", seed=0)
    with pytest.raises(ValueError) as error:
        detect_layout(tmp_path / "photos")
    message = str(error.value)
    for expected in ("transforms_train.json", "transforms.json", "cameras.bin", "ns-process-data"):
        assert expected in message


def test_missing_folder_and_colmap_without_images(tmp_path):
    with pytest.raises(ValueError, match="neither a folder"):
        detect_layout(tmp_path / "nope")
    data = make_colmap(tmp_path / "c")
    for f in (data / "images").iterdir():
        f.unlink()
    (data / "images").rmdir()
    with pytest.raises(ValueError, match="no images/ folder"):
        detect_layout(data)


@pytest.mark.slow
def test_ns_train_on_unknown_folder_fails_before_training(tmp_path):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "out"
    out.mkdir()
    proc = train(tmp_path / "empty", out)
    assert proc.returncode != 0
    text = " ".join((proc.stdout + proc.stderr).split())
    assert "no known layout" in text
    assert not list(out.rglob("*.ckpt"))
