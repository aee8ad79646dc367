"""A user's own capture, end to end on a CPU: horns' photos without their poses -> ns-process-data -> ns-train
poro-nerfacto -> ns-eval, against the same training on the given poses; then the videos and exports on the run.

    python -m benchmarks.own_capture --data-root ../shared/data \
        --work-dir benchmarks/runs/own_capture

Needs COLMAP (``apt-get install -y colmap``: Debian's 3.8, built without CUDA) and ffmpeg. ~16 minutes on 2 cores;
run it under the CPU lock (it trains and renders). Every step is the nerfstudio command a user types, run in
``--work-dir`` from this interpreter's ``bin``; a failing command stops the script (non-zero exit) with its log's tail.

1. The 62 photos of ``horns/images_8`` are copied alone into ``WORK/photos`` (no ``transforms.json``, no
   ``poses_bounds.npy``).
2. ``ns-process-data images --matching-method exhaustive --no-gpu`` (its default ``vocab_tree`` downloads a file).
   Checked: every photo registered, and each ``frame_%05d.png`` holds the pixels of the photo of that rank in sorted
   name order (the mapping step 4 relies on).
3. The recovered poses against the given (LLFF) ones: a similarity fit (Umeyama) of the camera centres, the centres'
   residuals as a percentage of the given cameras' spread (their largest pairwise distance), and each camera's
   rotation after the fit against the given one (degrees).
4. The capture's ``transforms.json`` is given horns' own split (``train_filenames``/``val_filenames``/
   ``test_filenames``, through the mapping of step 2): a processed folder has no split, and nerfstudio would then
   hold out 10 % of the photos itself, so the two runs would not score the same photos.
5. ``ns-train poro-nerfacto --max-num-iterations STEPS`` on the capture and on ``horns`` itself (its given poses),
   one after the other; ``ns-eval`` on each: test PSNR and SSIM on the same 8 photos.
6. On the capture's run, as the README's "After training" section lists them: ``ns-render interpolate`` and
   ``spiral``, ``python -m poro_nerfstudio.export.camera_path --kind spiral`` then ``ns-render camera-path``;
   ``ns-export pointcloud``, then ``tsdf`` and ``poisson`` in the point cloud's 2-98 % box (nerfstudio's default
   box, [-1, 1]^3, holds the cameras of a forward-facing capture, not the scene; ``tsdf`` takes it as
   ``--bounding-box-min/max``, ``poisson`` as ``--obb-*``, the only box it reads). Checked: each video's frame count
   and size (ffprobe), each export's points or faces (open3d), and whether each video is upright: its first frame
   (the first eval camera's pose, or ``radius`` from it for the spirals) is compared with that camera's photo as
   rendered and turned by 180 degrees, and the better match is reported.

Writes the Markdown report ``--out`` (default ``benchmarks/results/own_capture_horns.md``): the header of facts
(commit, machine, command), one table per step. ``tests/test_own_capture.py`` runs the same recipe on 12 photos.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from benchmarks import provenance
from benchmarks.cli import DEFAULT_RESULTS_DIR
from benchmarks.files import write_text
from benchmarks.reports import fmt, markdown_header, markdown_table

BIN = Path(sys.executable).parent


class StepFailed(RuntimeError):
    """A step of the recipe failed; the message names the command and ends with its log's tail."""


def run(args: Sequence[str], cwd: Path, log: Path) -> float:
    """Run one command in ``cwd`` with its output in ``log``; its wall time in seconds. Raises :class:`StepFailed`
    (with the log's tail) on a non-zero exit."""
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.run([str(a) for a in args], cwd=cwd, stdout=f, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - start
    if rc != 0:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-30:])
        raise StepFailed(f"{' '.join(map(str, args))} exited {rc} after {wall:.0f} s; the end of {log}:\n{tail}")
    return wall


def ns(name: str) -> str:
    """The path of nerfstudio's command ``name`` beside this interpreter (the venv's ``bin``)."""
    return str(BIN / name)


# --- step 2: the photos and the frames -----------------------------------------------------------------------------


def frame_names(photos: Sequence[Path]) -> Dict[str, str]:
    """Photo name -> the ``frame_%05d.png`` ns-process-data gives it (rank in sorted name order, from 1)."""
    return {p.name: f"frame_{i:05d}.png" for i, p in enumerate(sorted(photos, key=lambda p: p.name), start=1)}


def check_frames(photos: Sequence[Path], capture: Path, names: Dict[str, str]) -> int:
    """The number of photos registered; raises unless every one is and each frame holds its photo's pixels."""
    from PIL import Image

    frames = json.loads((capture / "transforms.json").read_text())["frames"]
    registered = {Path(f["file_path"]).name for f in frames}
    missing = sorted(n for n, fr in names.items() if fr not in registered)
    if missing:
        raise StepFailed(f"COLMAP registered {len(registered)} of {len(names)} photos; not: {missing[:5]}...")
    for p in photos:
        if not np.array_equal(np.asarray(Image.open(p)), np.asarray(Image.open(capture / "images" / names[p.name]))):
            raise StepFailed(f"{capture / 'images' / names[p.name]} is not {p.name}: the name mapping is wrong")
    return len(registered)


# --- step 3: the poses ---------------------------------------------------------------------------------------------


def umeyama(src: np.ndarray, dst: np.ndarray) -> Tuple[float, np.ndarray, np.ndarray]:
    """Scale ``s``, rotation ``R`` and translation ``t`` minimising ``sum |s R src_i + t - dst_i|^2`` (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt))
    rot = u @ d @ vt
    scale = float(np.trace(np.diag(sig) @ d) / (a**2).sum(1).mean())
    return scale, rot, mu_d - scale * rot @ mu_s


def compare_poses(capture: Path, given: Path, names: Dict[str, str]) -> Dict[str, float]:
    """The recovered camera centres and rotations against the given ones after a similarity fit of the centres."""
    rec = {Path(f["file_path"]).name: np.array(f["transform_matrix"]) for f in
           json.loads((capture / "transforms.json").read_text())["frames"]}  # fmt: skip
    ref = {names[Path(f["file_path"]).name]: np.array(f["transform_matrix"]) for f in
           json.loads((given / "transforms.json").read_text())["frames"]}  # fmt: skip
    keys = sorted(ref)
    if len(keys) < 3:
        raise StepFailed(f"a similarity fit needs 3 or more cameras, got {len(keys)}")
    src = np.stack([rec[k][:3, 3] for k in keys])
    dst = np.stack([ref[k][:3, 3] for k in keys])
    scale, rot, shift = umeyama(src, dst)
    residual = np.linalg.norm(scale * src @ rot.T + shift - dst, axis=1)
    spread = max(np.linalg.norm(dst[i] - dst[j]) for i in range(len(dst)) for j in range(i))
    angles = []
    for k in keys:
        rel = ref[k][:3, :3].T @ (rot @ rec[k][:3, :3])
        angles.append(np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))))
    return {"cameras": len(keys), "residual_median_pct": 100 * float(np.median(residual)) / spread,
            "residual_max_pct": 100 * float(residual.max()) / spread, "rotation_median_deg": float(np.median(angles)),
            "rotation_max_deg": float(np.max(angles))}  # fmt: skip


# --- step 4: the split ---------------------------------------------------------------------------------------------


def give_split(capture: Path, given: Path, names: Dict[str, str]) -> Dict[str, int]:
    """Write horns' train/val/test split into the capture's transforms.json, in the capture's frame names."""
    meta = json.loads((given / "transforms.json").read_text())
    out = json.loads((capture / "transforms.json").read_text())
    sizes = {}
    for key in ("train_filenames", "val_filenames", "test_filenames"):
        out[key] = [f"images/{names[Path(n).name]}" for n in meta[key]]
        sizes[key] = len(out[key])
    (capture / "transforms.json").write_text(json.dumps(out, indent=2))
    return sizes


# --- step 6: the videos and exports --------------------------------------------------------------------------------


def video_facts(path: Path) -> Tuple[int, int, int]:
    """(frames, width, height) of an mp4, read by ffprobe."""
    out = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                          "stream=nb_read_frames,width,height", "-of", "json", str(path)],
                         capture_output=True, text=True, check=True).stdout  # fmt: skip
    s = json.loads(out)["streams"][0]
    return int(s["nb_read_frames"]), int(s["width"]), int(s["height"])


def first_frame(path: Path) -> np.ndarray:
    """An mp4's first frame, float64 RGB in [0, 1], ``[H, W, 3]``."""
    import mediapy

    return np.asarray(mediapy.read_video(str(path))[0], dtype=np.float64) / 255.0


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two images in [0, 1]."""
    return float(-10 * np.log10(np.mean((a - b) ** 2)))


def upright(frame: np.ndarray, photo_path: Path) -> Tuple[float, float]:
    """PSNR of a video's first frame against the photo, and against the photo turned by 180 degrees (both resized
    to the frame)."""
    from PIL import Image

    h, w = frame.shape[:2]
    photo = np.asarray(Image.open(photo_path).convert("RGB").resize((w, h), Image.BILINEAR), dtype=np.float64) / 255
    return psnr(frame, photo), psnr(frame, photo[::-1, ::-1])


def first_eval_photo(work: Path, config: Path) -> Path:
    """The photo of the run's first eval camera (the start of ns-render's interpolate and spiral paths)."""
    import yaml

    cfg = yaml.load(config.read_text(), Loader=yaml.Loader)
    parser = cfg.pipeline.datamanager.dataparser
    if cfg.pipeline.datamanager.data is not None:  # ns-train --data sets the datamanager's, which wins
        parser.data = cfg.pipeline.datamanager.data
    with contextlib.chdir(work):  # the config's data path is relative to the folder ns-train ran in
        outputs = parser.setup().get_dataparser_outputs(split="test")
    path = Path(outputs.image_filenames[0])
    return path if path.is_absolute() else work / path


def cloud_box(ply: Path, low: float = 2.0, high: float = 98.0) -> Tuple[List[float], List[float], int]:
    """The point cloud's per-axis ``low``-``high`` percentile box (rounded to 1e-3) and its number of points."""
    import open3d as o3d

    points = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    return (np.percentile(points, low, axis=0).round(3).tolist(), np.percentile(points, high, axis=0).round(3).tolist(),
            len(points))  # fmt: skip


def faces(ply: Path) -> int:
    """The number of triangles of a mesh file."""
    import open3d as o3d

    return len(o3d.io.read_triangle_mesh(str(ply)).triangles)


def intrinsics(capture: Path) -> str:
    """The camera COLMAP recovered (ns-process-data's ``transforms.json``): model, focal lengths, principal point,
    distortion."""
    meta = json.loads((capture / "transforms.json").read_text())
    dist = ", ".join(f"{k} {meta[k]:.4f}" for k in ("k1", "k2", "p1", "p2") if k in meta)
    return (f"{meta.get('camera_model')} {meta['w']}x{meta['h']}: fl {meta['fl_x']:.1f} / {meta['fl_y']:.1f}, "
            f"principal point ({meta['cx']:.1f}, {meta['cy']:.1f}); {dist}")  # fmt: skip


def obb_args(box_min: Sequence[float], box_max: Sequence[float]) -> List[object]:
    """ns-export's oriented-box flags for the axis-aligned box ``[box_min, box_max]`` (``ns-export poisson`` crops
    only by ``--obb-*``: its ``--bounding-box-*`` flags are read by nothing in nerfstudio 1.1.5)."""
    centre = [round((a + b) / 2, 3) for a, b in zip(box_min, box_max)]
    scale = [round(b - a, 3) for a, b in zip(box_min, box_max)]
    return ["--obb-center", *centre, "--obb-rotation", 0, 0, 0, "--obb-scale", *scale]


def run_recipe(work: Path, given: Path, photos: Sequence[Path], steps: int, downscale: int) -> Dict[str, object]:
    """Steps 2-6 of the module docstring in ``work`` (which holds ``photos/``); what the report needs."""
    logs = work / "logs"
    names = frame_names(photos)
    res: Dict[str, object] = {"times": {}, "scores": {}, "after": []}
    times, scores, after = res["times"], res["scores"], res["after"]
    times["process"] = run([ns("ns-process-data"), "images", "--data", "photos", "--output-dir", "capture",
                            "--matching-method", "exhaustive", "--no-gpu"], work, logs / "process.log")  # fmt: skip
    res["registered"] = check_frames(photos, work / "capture", names)
    res["camera"] = intrinsics(work / "capture")
    res["poses"] = compare_poses(work / "capture", given, names)
    res["split"] = give_split(work / "capture", given, names)
    for tag, data in {"colmap": work / "capture", "given": given}.items():
        times[f"train_{tag}"] = run([ns("ns-train"), "poro-nerfacto", "--data", data, "--output-dir", "outputs",
                                     "--experiment-name", "capture", "--timestamp", tag, "--vis", "tensorboard",
                                     "--max-num-iterations", steps, "--steps-per-save", steps],
                                    work, logs / f"train_{tag}.log")  # fmt: skip
        config = work / "outputs" / "capture" / "poro-nerfacto" / tag / "config.yml"
        times[f"eval_{tag}"] = run([ns("ns-eval"), "--load-config", config, "--output-path", f"eval_{tag}.json"],
                                   work, logs / f"eval_{tag}.log")  # fmt: skip
        scores[tag] = json.loads((work / f"eval_{tag}.json").read_text())["results"]
    config = work / "outputs" / "capture" / "poro-nerfacto" / "colmap" / "config.yml"
    down = ["--downscale-factor", downscale]
    videos = {
        "interp.mp4": [ns("ns-render"), "interpolate", "--load-config", config, "--output-path", "renders/interp.mp4",
                       "--pose-source", "eval", "--interpolation-steps", 4, "--frame-rate", 8, *down],
        "spiral.mp4": [ns("ns-render"), "spiral", "--load-config", config, "--output-path", "renders/spiral.mp4",
                       "--seconds", 3, "--frame-rate", 8, *down],
    }  # fmt: skip
    for name, cmd in videos.items():
        after.append((f"ns-render {cmd[1]}", name, run(cmd, work, logs / f"{name}.log")))
    wall = run([sys.executable, "-m", "poro_nerfstudio.export.camera_path", "--load-config", config, "--output-path",
                "spiral_path.json", "--kind", "spiral", "--seconds", 3, "--frame-rate", 8], work,
               logs / "camera_path.log")  # fmt: skip
    wall += run([ns("ns-render"), "camera-path", "--load-config", config, "--camera-path-filename", "spiral_path.json",
                 "--output-path", "renders/path.mp4", *down], work, logs / "path.mp4.log")  # fmt: skip
    after.append(("camera_path --kind spiral, then ns-render camera-path (two start-ups)", "path.mp4", wall))
    wall = run([ns("ns-export"), "pointcloud", "--load-config", config, "--output-dir", "exports/pc",
                "--num-points", 50000, "--normal-method", "open3d"], work, logs / "pointcloud.log")  # fmt: skip
    after.append(("ns-export pointcloud", "point_cloud.ply", wall))
    box_min, box_max, res["num_points"] = cloud_box(work / "exports/pc/point_cloud.ply")
    res["box"] = (box_min, box_max)
    box = ["--bounding-box-min", *box_min, "--bounding-box-max", *box_max]
    wall = run([ns("ns-export"), "tsdf", "--load-config", config, "--output-dir", "exports/tsdf", "--texture-method",
                "tsdf", *down, *box], work, logs / "tsdf.log")  # fmt: skip
    after.append(("ns-export tsdf (--bounding-box-min/max: the box)", "tsdf_mesh.ply", wall))
    wall = run([ns("ns-export"), "poisson", "--load-config", config, "--output-dir", "exports/poisson",
                "--num-points", 50000, "--normal-method", "open3d", "--texture-method", "point_cloud",
                *obb_args(box_min, box_max)], work, logs / "poisson.log")  # fmt: skip
    after.append(("ns-export poisson (--obb-center/rotation/scale: the box)", "poisson_mesh.ply", wall))
    res["photo"] = first_eval_photo(work, config)
    res["videos"] = {name: (video_facts(work / "renders" / name), upright(first_frame(work / "renders" / name),
                                                                          res["photo"]))
                     for _, name, _ in after if name.endswith(".mp4")}  # fmt: skip
    res["faces"] = {name: faces(next((work / "exports").rglob(name))) for name in ("tsdf_mesh.ply", "poisson_mesh.ply")}
    return res


def write_report(out: Path, facts: Dict[str, str], work: Path, steps: int, photos: int, res: Dict[str, object]) -> str:
    """The Markdown report of :func:`run_recipe`'s results, written to ``out``; returns its text."""
    times, scores, poses, split = res["times"], res["scores"], res["poses"], res["split"]
    report = [markdown_header("A user's own capture: horns' photos through ns-process-data, then poro-nerfacto",
                              facts, [f"work folder: `{provenance.shown_path(work, '--work-dir')}` (logs under "
                                      "`logs/`)",
                                      f"{steps} training steps per run, one run at a time"])]  # fmt: skip
    report.append("\n## ns-process-data\n")
    report.append(markdown_table(
        ["photos", "registered", "wall s", "centre residual after a similarity fit, median / max (% of spread)",
         "rotation difference, median / max (deg)"],
        [[photos, res["registered"], fmt(times["process"], 0),
          f"{poses['residual_median_pct']:.2f} / {poses['residual_max_pct']:.2f}",
          f"{poses['rotation_median_deg']:.2f} / {poses['rotation_max_deg']:.2f}"]]))  # fmt: skip
    report.append(f"\nThe camera COLMAP recovered: {res['camera']}.\n")
    report.append("\nSplit written into the capture's transforms.json (horns' own): "
                  + ", ".join(f"{k} {v}" for k, v in split.items()) + ".\n")  # fmt: skip
    report.append("\n## Training on the recovered and on the given poses (ns-train, then ns-eval on the same photos)\n")
    report.append(markdown_table(
        ["poses", "train wall s", "eval wall s", "test PSNR", "SSIM", "views"],
        [[tag, fmt(times[f"train_{tag}"], 0), fmt(times[f"eval_{tag}"], 0), fmt(scores[tag]["psnr"], 3),
          fmt(scores[tag]["ssim"], 3), split["test_filenames"]] for tag in scores]))  # fmt: skip
    report.append("\n## Videos and exports on the recovered poses' run\n")
    rows = []
    for command, name, wall in res["after"]:
        if name in res["videos"]:
            (frames, w, h), (same, turned) = res["videos"][name]
            what = (f"{frames} frames of {w}x{h}; first frame vs photo {same:.2f} dB, vs the photo turned 180 deg "
                    f"{turned:.2f} dB: {'upright' if same > turned else 'UPSIDE DOWN'}")  # fmt: skip
        elif name == "point_cloud.ply":
            what = f"{res['num_points']} points; 2-98 % box {res['box'][0]} .. {res['box'][1]}"
        else:
            what = f"{res['faces'][name]} faces"
        rows.append([command, name, what, fmt(wall, 0)])
    report.append(markdown_table(["command", "file", "result", "wall s (each start-up ~10 s)"], rows))
    report.append(f"\nThe first eval photo the videos are compared with: `{res['photo'].name}`.\n")
    text = "".join(report)
    write_text(out, text)
    return text


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-root", type=Path, required=True, help="folder holding horns/ (../shared/data)")
    parser.add_argument("--work-dir", type=Path, required=True, help="scratch folder (emptied first)")
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "own_capture_horns.md")
    parser.add_argument("--steps", type=int, default=600, help="training iterations of each run")
    parser.add_argument("--downscale", type=int, default=4, help="ns-render/ns-export tsdf downscale factor")
    args = parser.parse_args(argv)
    facts = provenance.facts()
    given = (args.data_root / "horns").resolve()
    if shutil.which("colmap") is None:
        raise SystemExit("colmap is not on PATH: apt-get install -y colmap (ns-process-data runs it)")
    work = args.work_dir.resolve()
    if work.exists():
        shutil.rmtree(work)
    (work / "photos").mkdir(parents=True)
    photos = sorted((given / "images_8").glob("*.png"))
    for p in photos:
        shutil.copy2(p, work / "photos" / p.name)
    try:
        res = run_recipe(work, given, photos, args.steps, args.downscale)
    except StepFailed as e:
        print(e, file=sys.stderr)
        return 1
    print(write_report(args.out.resolve(), provenance.finish(facts), args.work_dir, args.steps, len(photos), res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
