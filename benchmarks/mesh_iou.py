"""Geometry, measured: the level-set mesh's silhouette IoU on the protocol's test views, beside the renderer's.

For one trained poro-nerfacto or poro-plenoxels run (``--method``) of a Blender scene, on each of the 25 protocol
views (r_0, r_8, ..., r_192):

==================  =====================================================================================  ======
metric              definition                                                                             better
==================  =====================================================================================  ======
mesh IoU            IoU of the ``rho = level`` mesh's silhouette (:mod:`poro_nerfstudio.export.mesh_silhouette`)  higher
                    and the ground truth's ``alpha > 0.5``
render IoU          IoU of the render's ``accumulation > 0.5`` and ``alpha > 0.5``                         higher
silhouette error    ``mean |accumulation - alpha|`` (:mod:`benchmarks.evaluation`)                          lower
floater mass        ``mean(accumulation where alpha == 0)`` (:mod:`benchmarks.evaluation`)                  lower
==================  =====================================================================================  ======

The mesh is :func:`poro_nerfstudio.export.level_set.level_set_mesh` at ``--resolution``, one per ``--levels`` (0.5, the
level the model defines, and lower ones: the renderer makes a pixel opaque over several samples of lower rho, so the
0.5 surface lies inside the object); its silhouette is rasterised at pixel centres (every projected triangle's
bounding box, vectorised in torch: 0.06 s per 200x200 view for a 319k-face mesh on this CPU), so meshing and the
renderer dominate the time. Mesh precision is the fraction of the mesh's silhouette on the object. The mesh IoU scores the geometry alone
(a surface, no transparency); the renderer's numbers score what the images show.

Usage (``--scene`` trains with ``ns-train`` first, into ``--runs-dir``, and reuses a run it trained there before;
``--load-config`` scores an existing run)::

    python -m benchmarks.mesh_iou --scene bundled --steps 1000
    python -m benchmarks.mesh_iou --scene lego_200 --steps 1200
    python -m benchmarks.mesh_iou --scene lego_200 --steps 1200 \
        --method poro-plenoxels --name lego_200_plenoxels
    python -m benchmarks.mesh_iou --load-config outputs/.../config.yml
    python -m benchmarks.mesh_iou --run-dir benchmarks/runs/<run_id> --name N

Writes ``--out-dir``/``mesh_iou_<name>.md`` (the header facts, the summary, the per-view table) and ``.json`` (the
summary), and prints the Markdown.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch

from benchmarks import provenance
from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR, quiet_warnings
from benchmarks.evaluation import load_ground_truth, view_metrics
from benchmarks.files import write_json, write_text
from benchmarks.reports import fmt, markdown_header, markdown_table
from benchmarks.scenes import PROTOCOL_EVERY, PROTOCOL_VIEWS, protocol_scene, resolve_scene
from poro_nerfstudio.export.level_set import check_level

BUNDLED = provenance.REPO / "poro_nerfstudio" / "data" / "scene_data" / "mic_100"  # its test split is the 25 protocol views
SILHOUETTE_ALPHA = 0.5  # ground truth and render: a pixel is in the silhouette above this alpha / accumulation


def train(scene: Path, steps: int, out: Path, method: str = "poro-nerfacto") -> Tuple[Path, str]:
    """``ns-train <method>`` on ``scene`` for ``steps`` (the method's defaults otherwise): its config.yml, and a
    note of the training's wall time. A run already trained there is reused, with the time it took then."""
    run_dir = out / scene.name / method / f"steps{steps}"
    timing = run_dir / "train_wall_s.txt"
    if (run_dir / "config.yml").is_file() and timing.is_file():
        return run_dir / "config.yml", f"trained for {steps} steps in {timing.read_text().strip()} s wall (with " \
            "start-up), by an earlier call of this command; reused"
    ns_train = Path(sys.executable).parent / "ns-train"
    t0 = time.perf_counter()
    cmd = [str(ns_train), method, "--data", str(scene), "--output-dir", str(out), "--experiment-name",
           scene.name, "--timestamp", f"steps{steps}", "--max-num-iterations", str(steps), "--steps-per-save",
           str(steps), "--vis", "tensorboard"]  # fmt: skip
    subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    seconds = f"{time.perf_counter() - t0:.0f}"
    write_text(timing, seconds)
    return run_dir / "config.yml", f"ns-train {method}, trained here for {steps} steps in {seconds} s wall (with " \
        "start-up)"


def protocol_indices(dataset: Any) -> List[int]:
    """Indices of the protocol's views (``r_<n>``, ``n % 8 == 0``) in ``dataset``; exits unless there are 25."""
    names = [Path(f).stem for f in dataset.image_filenames]
    picked = [i for i, n in enumerate(names) if n.startswith("r_") and int(n[2:]) % PROTOCOL_EVERY == 0]
    if len(picked) != PROTOCOL_VIEWS:
        raise SystemExit(f"the run's eval split has {len(picked)} protocol views (r_<n>, n % {PROTOCOL_EVERY} == 0), "
                         f"not {PROTOCOL_VIEWS}: train on a Blender scene's full test split (200 views) or on its "
                         "protocol folder (benchmarks.scenes.protocol_scene).")
    return picked


@torch.no_grad()
def score(config: Optional[Path], resolution: int, levels: Sequence[float], run_dir: Optional[Path] = None
          ) -> Dict[str, Any]:  # fmt: skip
    """Extract the meshes of the run (an ns-train ``config``, or a harness ``run_dir``) at ``levels``; score them and
    the renderer on the protocol views."""
    from nerfstudio.utils.eval_utils import eval_setup

    from benchmarks.runs import load_trained
    from poro_nerfstudio.export.level_set import level_set_mesh
    from poro_nerfstudio.export.mesh_silhouette import camera_silhouette, silhouette_iou

    if run_dir is not None:
        pipeline, step = load_trained(run_dir)
        config = run_dir
    else:
        _, pipeline, _, step = eval_setup(config, test_mode="test")
    model, dataset = pipeline.model, pipeline.datamanager.eval_dataset
    meshes, mesh_s = [], []
    for level in levels:
        t0 = time.perf_counter()
        meshes.append(level_set_mesh(model, resolution, level))
        mesh_s.append(time.perf_counter() - t0)
    views = []
    for i in protocol_indices(dataset):
        gt_rgb, alpha = load_ground_truth(dataset.image_filenames[i])
        if alpha is None:
            raise SystemExit(f"{dataset.image_filenames[i]} has no alpha: the silhouette IoU needs a Blender scene.")
        target = alpha > SILHOUETTE_ALPHA
        t0 = time.perf_counter()
        silhouettes = [camera_silhouette(mesh, dataset.cameras, i) for mesh in meshes]
        raster_s = (time.perf_counter() - t0) / len(meshes)
        outputs = model.get_outputs_for_camera(dataset.cameras[i : i + 1].to(model.device))
        rendered = view_metrics(outputs, gt_rgb, alpha)
        render_mask = outputs["accumulation"].float().cpu()[..., 0] > SILHOUETTE_ALPHA
        views.append({
            "view": Path(dataset.image_filenames[i]).stem,
            "mesh_iou": [silhouette_iou(silhouette, target) for silhouette in silhouettes],
            "mesh_precision": [float((silhouette & target).sum() / silhouette.sum().clamp(min=1))
                               for silhouette in silhouettes],
            "render_iou": silhouette_iou(render_mask, target), "raster_s": raster_s, **rendered,
        })  # fmt: skip
    mean = lambda key: statistics.fmean(v[key] for v in views)  # noqa: E731
    mesh_mean = lambda key, k: statistics.fmean(v[key][k] for v in views)  # noqa: E731
    return {
        "config": str(config), "step": step, "views": views,
        "meshes": [{"level": level, "faces": len(mesh.faces), "watertight": bool(mesh.is_watertight), "mesh_s": s,
                    "mesh_iou": mesh_mean("mesh_iou", k), "mesh_precision": mesh_mean("mesh_precision", k)}
                   for k, (level, mesh, s) in enumerate(zip(levels, meshes, mesh_s))],
        **{key: mean(key) for key in ("render_iou", "silhouette_error", "floater_mass", "psnr")},
        "raster_s": statistics.median(v["raster_s"] for v in views),
    }  # fmt: skip


def report(result: Dict[str, Any], facts: Dict[str, str], scene: str, resolution: int) -> str:
    extra = [f"scene: {scene}; run: `{result['config']}` (step {result['step']})",
             f"meshes: rho = level on a {resolution}^3 grid over the field's box, marching cubes (scikit-image)",
             f"protocol: the {PROTOCOL_VIEWS} test views r_0, r_8, ..., r_192; silhouettes: alpha > "
             f"{SILHOUETTE_ALPHA} (ground truth), accumulation > {SILHOUETTE_ALPHA} (render)",
             "mesh precision: the fraction of the mesh's silhouette pixels that are object pixels"]  # fmt: skip
    text = markdown_header(f"Level-set mesh silhouette IoU: {scene.split(';')[0]}", provenance.finish(facts), extra)
    text += "\nThe renderer, on the same views:\n" + markdown_table(
        ["render IoU (acc > 0.5)", "silhouette error", "floater mass", "test PSNR"],
        [[fmt(result["render_iou"], 4), fmt(result["silhouette_error"], 4), fmt(result["floater_mass"], 4),
          fmt(result["psnr"], 2)]],
    )  # fmt: skip
    text += "\nThe meshes (means over the views):\n" + markdown_table(
        ["level (rho)", "mesh IoU", "mesh precision", "faces", "watertight", "mesh s"],
        [[m["level"], fmt(m["mesh_iou"], 4), fmt(m["mesh_precision"], 4), m["faces"], m["watertight"],
          fmt(m["mesh_s"], 1)] for m in result["meshes"]],
    )  # fmt: skip
    levels = [m["level"] for m in result["meshes"]]
    text += f"\nPer view (rasterising a mesh: {result['raster_s']:.3f} s per view, median):\n" + markdown_table(
        ["view", *(f"mesh IoU, rho = {level}" for level in levels), "render IoU", "silhouette error", "floater mass",
         "PSNR"],
        [[v["view"], *(fmt(x, 4) for x in v["mesh_iou"]), fmt(v["render_iou"], 4), fmt(v["silhouette_error"], 4),
          fmt(v["floater_mass"], 4), fmt(v["psnr"], 2)] for v in result["views"]],
    )  # fmt: skip
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--scene", help="'bundled' (the 100x100 mic), or a Blender scene folder or name under "
                                        "--data-root (e.g. lego_200): trained with ns-train first")  # fmt: skip
    source.add_argument("--load-config", type=Path, help="an existing run's config.yml to score")
    source.add_argument("--run-dir", type=Path, help="a benchmark harness run folder (state.json and a checkpoint), "
                        "e.g. one of a variants study's runs, to score at its last point")
    parser.add_argument("--steps", type=int, default=1000, help="training iterations with --scene")
    parser.add_argument("--method", choices=("poro-nerfacto", "poro-plenoxels"), default="poro-nerfacto",
                        help="the method --scene trains")  # fmt: skip
    parser.add_argument("--resolution", type=int, default=256, help="marching-cubes grid vertices per axis")
    parser.add_argument("--levels", type=float, nargs="+", default=[0.5, 0.2, 0.1], help="the surfaces' porosity")
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    parser.add_argument("--runs-dir", type=Path, default=provenance.REPO / "outputs" / "mesh_iou",
                        help="where --scene's training run goes")  # fmt: skip
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_RESULTS_DIR)
    parser.add_argument("--name", help="the result file's suffix: mesh_iou_<name>.md (default: the scene's name)")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_warnings()
    facts = provenance.facts()
    if args.scene is not None:
        if args.scene == "bundled":
            scene, folder = "bundled mic_100", BUNDLED
        else:
            folder = resolve_scene(args.scene, args.data_root)
            scene, folder = folder.name, protocol_scene(folder, args.runs_dir / "scenes")
        config, note = train(folder, args.steps, args.runs_dir, args.method)
        extra_note = f"; {note}"
        name = args.name or folder.name.split("_every")[0]
        shown = provenance.shown_path(config, "--runs-dir", under=args.runs_dir)
    elif args.run_dir is not None:
        config, scene, extra_note = None, f"harness run {args.run_dir.name}", ""
        name = args.name or args.run_dir.name
        shown = provenance.shown_path(args.run_dir, "--run-dir")
    else:
        shown = provenance.shown_path(args.load_config, "--load-config")
        config, scene, extra_note = args.load_config, shown, ""
        name = args.name or "run"
    for level in args.levels:
        check_level(level)
    # the report and the summary name the run as the command does (a machine-local path as its placeholder)
    result = {**score(config, args.resolution, args.levels, run_dir=args.run_dir), "config": shown}
    text = report(result, facts, scene + extra_note, args.resolution)
    write_text(args.out_dir / f"mesh_iou_{name}.md", text)
    summary = {k: result[k] for k in ("step", "render_iou", "silhouette_error", "floater_mass", "psnr")}
    summary["config"] = str(result["config"])
    summary["command"] = facts["command"]
    summary["meshes"] = [{k: m[k] for k in ("level", "mesh_iou", "mesh_precision", "faces")} for m in result["meshes"]]
    write_json(args.out_dir / f"mesh_iou_{name}.json", summary)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
