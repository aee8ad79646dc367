"""Tier 4, wiring: a user's own photos -> ``ns-process-data images`` (COLMAP, CPU) -> ``ns-train poro-nerfacto
--data`` -> ``ns-eval``, on a dozen of horns' photos without their poses; and the helpers of
``benchmarks/own_capture.py`` (the full recipe on all 62 photos, with the comparison against the given
poses: ``benchmarks/results/own_capture_horns.md``).

The end-to-end test needs COLMAP (``apt-get install -y colmap``, as the README's "Using it on your own data" says)
and the benchmark scenes beside the repository (``../shared/data``, whose photos carry no licence to bundle them);
it is skipped, with the reason, where either is missing.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from tests.test_end_to_end import BIN, RAYS, run

from benchmarks import own_capture

HORNS = Path(__file__).resolve().parents[3] / "shared" / "data" / "horns"
PHOTOS = 12  # consecutive photos of the forward-facing capture: 66 pairs to match exhaustively, ~20 s here


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, 3))
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    rot = rot @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 3.0])
    scale, r, t = own_capture.umeyama(src, dst)
    assert scale == pytest.approx(2.5, rel=1e-9)
    np.testing.assert_allclose(r, rot, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-9)
    # A mirror image is not a rotation: the fit must keep det(R) = +1.
    _, r_mirror, _ = own_capture.umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(r_mirror) == pytest.approx(1.0)


def test_frame_names_follow_sorted_photo_names(tmp_path: Path):
    """ns-process-data names frames by rank in sorted order; the mapping must not follow the order given."""
    names = own_capture.frame_names([tmp_path / "b.png", tmp_path / "c.png", tmp_path / "a.png"])
    assert names == {"a.png": "frame_00001.png", "b.png": "frame_00002.png", "c.png": "frame_00003.png"}


def test_give_split_writes_the_given_split_in_frame_names(tmp_path: Path):
    given, capture = tmp_path / "given", tmp_path / "capture"
    given.mkdir(), capture.mkdir()
    (given / "transforms.json").write_text(json.dumps({
        "train_filenames": ["images_8/a.png", "images_8/c.png"], "val_filenames": ["images_8/b.png"],
        "test_filenames": ["images_8/b.png"], "frames": []}))  # fmt: skip
    (capture / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "images/frame_00001.png"}]}))
    names = own_capture.frame_names([Path("a.png"), Path("b.png"), Path("c.png")])
    sizes = own_capture.give_split(capture, given, names)
    meta = json.loads((capture / "transforms.json").read_text())
    assert meta["train_filenames"] == ["images/frame_00001.png", "images/frame_00003.png"]
    assert meta["test_filenames"] == ["images/frame_00002.png"]
    assert sizes == {"train_filenames": 2, "val_filenames": 1, "test_filenames": 1}
    assert meta["frames"] == [{"file_path": "images/frame_00001.png"}]


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_compare_poses_undoes_a_similarity_and_measures_what_is_left(tmp_path: Path):
    """Recovered poses = the given ones in another frame (scale, rotation, shift), one camera turned by 2 degrees:
    the centres fit exactly and the turned camera is the only rotation difference. Fails on a transposed rotation
    or the fit applied to the wrong side."""
    rng = np.random.default_rng(1)
    given, capture = tmp_path / "given", tmp_path / "capture"
    given.mkdir(), capture.mkdir()
    scale, rot, shift = 0.3, _rotation([1, 2, 3], 0.9), np.array([0.5, -1.0, 2.0])
    ref, rec = [], []
    for i in range(8):
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = _rotation(rng.normal(size=3), rng.uniform(0, 3)), rng.normal(size=3) * 4
        back = np.eye(4)  # the given pose seen in the recovered frame: x_rec = R^T (x_given - t) / s
        back[:3, :3] = rot.T @ c2w[:3, :3] @ (_rotation([0, 1, 0], np.radians(2.0)) if i == 5 else np.eye(3))
        back[:3, 3] = rot.T @ (c2w[:3, 3] - shift) / scale
        ref.append({"file_path": f"images_8/p{i}.png", "transform_matrix": c2w.tolist()})
        rec.append({"file_path": f"images/frame_{i + 1:05d}.png", "transform_matrix": back.tolist()})
    (given / "transforms.json").write_text(json.dumps({"frames": ref}))
    (capture / "transforms.json").write_text(json.dumps({"frames": rec}))
    names = own_capture.frame_names([Path(f"p{i}.png") for i in range(8)])
    got = own_capture.compare_poses(capture, given, names)
    assert got["cameras"] == 8
    assert got["residual_max_pct"] < 1e-9
    assert got["rotation_median_deg"] < 1e-4  # arccos near 1: ~1e-6 deg of rounding
    assert got["rotation_max_deg"] == pytest.approx(2.0, abs=1e-4)


def test_obb_args_describe_the_axis_aligned_box():
    args = own_capture.obb_args([-1.0, 0.0, 2.0], [3.0, 1.0, 4.0])
    assert args == ["--obb-center", 1.0, 0.5, 3.0, "--obb-rotation", 0, 0, 0, "--obb-scale", 4.0, 1.0, 2.0]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("colmap") is None, reason="ns-process-data needs COLMAP: apt-get install -y colmap")
@pytest.mark.skipif(not (HORNS / "images_8").is_dir(), reason=f"needs the shared data: {HORNS}")
def test_own_photos_through_process_data_train_and_eval(tmp_path: Path):
    """Fails if ns-process-data cannot register the photos on a CPU offline, or if poro-nerfacto cannot train on and
    evaluate the folder it writes with ``--data`` alone (no dataparser subcommand)."""
    photos = tmp_path / "photos"
    photos.mkdir()
    chosen = sorted((HORNS / "images_8").glob("*.png"))[:PHOTOS]
    for p in chosen:
        shutil.copy2(p, photos / p.name)
    run([str(BIN / "ns-process-data"), "images", "--data", str(photos), "--output-dir", str(tmp_path / "capture"),
         "--matching-method", "exhaustive", "--no-gpu"], cwd=tmp_path)  # fmt: skip
    registered = own_capture.check_frames(chosen, tmp_path / "capture", own_capture.frame_names(chosen))
    assert registered == PHOTOS
    run([str(BIN / "ns-train"), "poro-nerfacto", "--data", str(tmp_path / "capture"), "--output-dir",
         str(tmp_path / "outputs"), "--experiment-name", "capture", "--timestamp", "run", "--max-num-iterations", "12",
         "--steps-per-save", "12", "--pipeline.datamanager.train-num-rays-per-batch", str(RAYS), "--vis",
         "tensorboard"], cwd=tmp_path)  # fmt: skip
    config = tmp_path / "outputs" / "capture" / "poro-nerfacto" / "run" / "config.yml"
    run([str(BIN / "ns-eval"), "--load-config", str(config), "--output-path", str(tmp_path / "eval.json")],
        cwd=tmp_path)  # fmt: skip
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    assert np.isfinite(results["psnr"]) and results["psnr"] > 8.0, results
