"""Benchmark: the time to render one frame of a trained run, as the viewer renders it, and where the time goes.

The viewer renders a frame with ``model.get_outputs_for_camera`` under ``torch.no_grad`` (nerfstudio's
``RenderStateMachine``), the whole frame in chunks of ``eval_num_rays_per_chunk`` rays. This benchmark does the same
for a test camera of the run's data rescaled to ``--width`` pixels (the aspect kept), ``--repeats`` times after one
warm-up, and reports the median frame time, its range, rays/s and the samples per ray. A second pass times the
model's steps (march, selection and field, colour head, compositing, the diagnostics and export outputs) by wrapping
them with timers: their sum is the frame's time less nerfstudio's chunking and concatenation.

Run (from the repo root, under the lock)::

    python -m benchmarks.bench_render \\
        --load-config outputs/mic/poro-nerfacto/main/config.yml --width 200 --name mic_200

Writes ``benchmarks/results/render_frame_<name>.md`` (``--out-dir``), headed by the command that made it.

``--viewer-state low_move`` renders each frame on a thread of nerfstudio's ``RenderStateMachine`` class in that state,
as the viewer's render thread is while the camera moves (:mod:`poro_nerfstudio.viewer.render_thread`: the model's coarser
preview), and adds the preview's PSNR against the exact frame. nerfstudio's line tracer (``SetTrace``, its render
interrupt) is not installed: its cost is the browser test's to measure.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import threading
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Dict, List, Optional, Sequence, Tuple, TypeVar

import torch

from benchmarks import provenance
from benchmarks.cli import DEFAULT_RESULTS_DIR
from benchmarks.files import write_text
from benchmarks.reports import fmt, markdown_header, markdown_table

STEPS = ("march", "select_and_evaluate", "field.colour_logits", "composite", "diagnostics.sample_counts",
         "diagnostics.export_outputs")  # fmt: skip
"""The model's steps in ``get_outputs`` order (model.py), timed in the breakdown pass."""


def load(config: Path):
    """The run's pipeline at its last checkpoint. ns-train writes a relative ``output_dir`` (``outputs``), which
    ``ns-eval`` reads from the folder training ran in; here a run whose checkpoints are not there is found beside its
    config (``<output_dir>/<experiment>/<method>/<timestamp>/config.yml``), from any folder."""
    from nerfstudio.utils.eval_utils import eval_setup

    def beside_the_config(cfg):
        if not cfg.get_checkpoint_dir().is_dir():
            cfg.output_dir = Path(config).resolve().parents[3]
        return cfg

    _, pipeline, _, _ = eval_setup(config, test_mode="test", update_config_callback=beside_the_config)
    return pipeline


def frame_camera(pipeline, index: int, width: int):
    """Test camera ``index`` rescaled so that it is ``width`` pixels wide (the height follows, floored)."""
    cameras = pipeline.datamanager.eval_dataset.cameras
    camera = cameras[index : index + 1]  # a new Cameras; rescaling it replaces its tensors, the dataset's stay
    camera.rescale_output_resolution(width / float(camera.width[0, 0]))
    return camera


def render(model, camera) -> Dict[str, torch.Tensor]:
    with torch.no_grad():
        return model.get_outputs_for_camera(camera)


T = TypeVar("T")


def on_viewer_thread(fn: Callable[[], T], state: str, output: str = "rgb", split: Optional[str] = None,
                     panel: bool = True) -> T:  # fmt: skip
    """``fn()`` called on a thread of nerfstudio's ``RenderStateMachine`` class in ``state`` (built without a viewer:
    the attributes :mod:`poro_nerfstudio.viewer.render_thread` reads are set by hand), showing ``output`` (and ``split`` in
    the split view); ``panel=False`` leaves those attributes out. ``fn``'s exception is re-raised here."""
    from nerfstudio.viewer.render_state_machine import RenderStateMachine

    thread = RenderStateMachine.__new__(RenderStateMachine)
    threading.Thread.__init__(thread, daemon=True)
    thread.state = state
    control_panel = SimpleNamespace(output_render=output, split=split is not None, split_output_render=split)
    thread.viewer = SimpleNamespace(control_panel=control_panel) if panel else SimpleNamespace()
    result: Dict[str, object] = {}

    def run() -> None:
        try:
            result["value"] = fn()
        except BaseException as error:  # noqa: BLE001 - re-raised on the caller's thread
            result["error"] = error

    thread.run = run
    thread.start()
    thread.join()
    if "error" in result:
        raise result["error"]
    return result["value"]


@contextmanager
def timed_steps(model, totals: Dict[str, float]):
    """Wrap the model's steps (:data:`STEPS`) so that each call adds its wall time to ``totals``."""
    from poro_nerfstudio.models import diagnostics

    def wrap(owner, attr: str, key: str):
        original = getattr(owner, attr)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                totals[key] += time.perf_counter() - t0

        setattr(owner, attr, timed)
        return owner, attr, original

    patched = []
    for key in STEPS:
        if key.startswith("field."):
            patched.append(wrap(model.field, key.split(".")[1], key))
        elif key.startswith("diagnostics."):
            patched.append(wrap(diagnostics, key.split(".")[1], key))
        else:
            patched.append(wrap(model, key, key))
    try:
        yield
    finally:
        for owner, attr, original in reversed(patched):
            if owner is model or owner is model.field:
                delattr(owner, attr)  # the instance attribute shadowed the class's method
            else:
                setattr(owner, attr, original)


def measure(model, camera, repeats: int, viewer_state: Optional[str] = None) -> Dict[str, object]:
    """Frame times (one warm-up, then ``repeats``), the step breakdown (``repeats`` more frames) and sample counts;
    with ``viewer_state``, every frame rendered on one thread standing for the viewer's render thread in that state
    (one thread for all of them, as the viewer keeps one while it runs: a thread per frame would time the start of a
    new OpenMP team each frame), and its PSNR against the exact frame."""
    if viewer_state is None:
        return _measure(model, camera, repeats)[0]
    result, preview = on_viewer_thread(lambda: _measure(model, camera, repeats), viewer_state)
    mse = float(((preview - render(model, camera)["rgb"]) ** 2).mean())
    result["viewer_state"] = viewer_state
    result["psnr_vs_exact"] = float("inf") if mse == 0 else -10.0 * math.log10(mse)
    volume, grid = getattr(model, "preview_volume", None), getattr(model, "occupancy_grid", None)
    result["occupied_cells"] = int(grid.binaries.sum()) if grid is not None else None
    result["bake"] = None if volume is None or viewer_state == "high" else {  # a resting frame uses none
        "subdivisions": volume.subdivisions, "vertices": int(volume.values.shape[0]),
        "cells": int((volume.slots >= 0).sum()), "seconds": volume.bake_seconds,
    }  # fmt: skip
    return result


def _measure(model, camera, repeats: int) -> Tuple[Dict[str, object], torch.Tensor]:
    """:func:`measure`'s result on the calling thread, and the last frame's rgb."""
    outputs = render(model, camera)  # warm-up: allocations, the coarse table's cache
    times: List[float] = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        outputs = render(model, camera)
        times.append(time.perf_counter() - t0)
    totals: Dict[str, float] = defaultdict(float)
    with timed_steps(model, totals):
        t0 = time.perf_counter()
        for _ in range(repeats):
            render(model, camera)
        wrapped = (time.perf_counter() - t0) / repeats
    rays = int(camera.width[0, 0]) * int(camera.height[0, 0])
    per_ray = lambda key: float(outputs[key].mean()) if key in outputs else None  # noqa: E731
    return {
        "times": times, "rays": rays, "wrapped_frame_s": wrapped,
        "steps": {k: totals[k] / repeats for k in STEPS},
        "marched_per_ray": per_ray("marched_samples_per_ray"), "evaluated_per_ray": per_ray("samples_per_ray"),
        "outputs": sorted(outputs), "viewer_state": None, "psnr_vs_exact": None,
    }, outputs["rgb"]  # fmt: skip


def report(result: Dict[str, object], facts: Dict[str, str], config: Path, camera_note: str) -> str:
    times = result["times"]
    median = statistics.median(times)
    head = markdown_header("One frame of a trained run, as the viewer renders it", facts,
                           [f"run: {config}", f"camera: {camera_note}",
                            f"{len(times)} frames after one warm-up; the breakdown from as many more, with timers"])  # fmt: skip
    frame = markdown_table(
        ["rays", "median s/frame", "min", "max", "frames/s", "rays/s", "marched/ray", "evaluated/ray"],
        [[result["rays"], fmt(median, 3), fmt(min(times), 3), fmt(max(times), 3), fmt(1 / median, 2),
          fmt(result["rays"] / median, 0), fmt(result["marched_per_ray"], 2), fmt(result["evaluated_per_ray"], 2)]],
    )  # fmt: skip
    wrapped = result["wrapped_frame_s"]
    rows = [[k, fmt(v, 4), fmt(100 * v / wrapped, 1)] for k, v in result["steps"].items()]
    rest = wrapped - sum(result["steps"].values())
    rows.append(["the rest (chunking, concatenation, ray generation)", fmt(rest, 4), fmt(100 * rest / wrapped, 1)])
    steps = markdown_table(["step", "s per frame", "% of the frame"], rows)
    if result.get("viewer_state"):
        frame += (f"\n\nRendered as the viewer's render thread in state `{result['viewer_state']}`; PSNR of its rgb "
                  f"against the exact frame: {fmt(result['psnr_vs_exact'], 2)} dB.")  # fmt: skip
        bake, moving = result.get("bake"), result["viewer_state"] != "high"
        if bake is not None:
            frame += (f" The field baked in the warm-up frame: {bake['cells']:,} occupied cells at s = "
                      f"{bake['subdivisions']}, {bake['vertices']:,} vertices, {fmt(bake['seconds'], 2)} s.")
        elif moving and result.get("occupied_cells") is not None:
            frame += (f" No bake: {result['occupied_cells']:,} occupied cells, more than `viewer_bake_vertices` "
                      "allows (or baking is off).")  # fmt: skip
    return (f"{head}\n## Frame time\n{frame}\n\n## Where the time goes (frame with timers: {fmt(wrapped, 3)} s)\n"
            f"{steps}\n\nOutputs: {', '.join(result['outputs'])}\n")  # fmt: skip


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--load-config", type=Path, help="a trained run's config.yml (ns-train)")
    source.add_argument("--run-dir", type=Path, help="a run of the benchmark harness (benchmarks.runs)")
    parser.add_argument("--width", type=int, default=200, help="frame width in pixels (the camera's aspect kept)")
    parser.add_argument("--camera", type=int, default=0, help="which test camera")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--name", required=True, help="result file: render_frame_<name>.md")
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_RESULTS_DIR)
    parser.add_argument("--viewer-state", choices=("low_move", "low_static", "high"), default=None,
                        help="render as the viewer's render thread in this state (low_move: while the camera moves)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.width < 1:
        parser.error("--repeats and --width must be positive")
    facts = provenance.facts()
    if args.run_dir is not None:
        from benchmarks.runs import load_trained

        pipeline = load_trained(args.run_dir)[0]
    else:
        pipeline = load(args.load_config)
    camera = frame_camera(pipeline, args.camera, args.width)
    note = f"test camera {args.camera} at {int(camera.width[0, 0])}x{int(camera.height[0, 0])}"
    result = measure(pipeline.model, camera, args.repeats, args.viewer_state)
    if args.load_config is not None:
        run = provenance.shown_path(args.load_config, "--load-config")
    else:
        run = provenance.shown_path(args.run_dir, "--run-dir")
    text = report(result, provenance.finish(facts), run, note)
    write_text(args.out_dir / f"render_frame_{args.name}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
