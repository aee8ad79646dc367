"""Measurement: what nerfstudio's render-interrupt line tracer costs a viewer frame.

nerfstudio's ``RenderStateMachine._render_img`` calls the model inside ``SetTrace(self.check_interrupt)``: a Python
trace function called on every line the frame executes. The model takes it off for the frame and checks the interrupt
once per chunk instead (``poro_nerfstudio.viewer.render_thread.interrupts_between_chunks``). This renders test camera 0 of a
run at each ``--widths`` on a ``RenderStateMachine`` thread (``benchmarks.bench_render.on_viewer_thread``), in the
moving (``low_move``) and resting (``high``) states, three ways, each twice, in the order line, bypass, none:

- ``line``: under nerfstudio's tracer with the model's bypass disabled (the code before the bypass);
- ``bypass``: under nerfstudio's tracer, the model as it is;
- ``none``: no tracer at all (the floor).

It prints the median frame time of ``--repeats`` frames after a warm-up, and the rgb's sum (the three must agree).
Results: ``docs/after_training.md``, Viewer.

    python tools/after_training/tracer_cost.py outputs/mic/poro-nerfacto/main/config.yml --widths 43 200
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import poro_nerfstudio.viewer.preview as viewer_preview  # noqa: E402
from benchmarks.bench_render import frame_camera, load, on_viewer_thread  # noqa: E402


def frame_times(model, camera, state: str, mode: str, repeats: int):
    """Median-ready frame times and the last rgb of ``repeats`` frames (after one) on a render thread in ``state``."""
    from nerfstudio.viewer_legacy.server import viewer_utils

    bypass = viewer_preview.interrupts_between_chunks
    if mode == "line":
        viewer_preview.interrupts_between_chunks = contextlib.nullcontext

    def job():
        thread = threading.current_thread()
        thread.interrupt_render_flag = False
        times, rgb = [], None
        for i in range(repeats + 1):
            tracer = viewer_utils.SetTrace(thread.check_interrupt) if mode != "none" else contextlib.nullcontext()
            t0 = time.perf_counter()
            with torch.no_grad(), tracer:
                rgb = model.get_outputs_for_camera(camera)["rgb"]
            if i:
                times.append(time.perf_counter() - t0)
        return times, rgb

    try:
        return on_viewer_thread(job, state)
    finally:
        viewer_preview.interrupts_between_chunks = bypass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--widths", type=int, nargs="+", default=[43, 200])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    pipeline = load(args.config)
    for width in args.widths:
        camera = frame_camera(pipeline, 0, width)
        size = f"{int(camera.width[0, 0])}x{int(camera.height[0, 0])}"
        for state in ("low_move", "high"):
            for mode in ("line", "bypass", "none") * 2:
                times, rgb = frame_times(pipeline.model, camera, state, mode, args.repeats)
                med = statistics.median(times)
                print(f"{state:8s} {size:8s} {mode:6s} median {med * 1000:7.1f} ms [{min(times) * 1000:.1f}, "
                      f"{max(times) * 1000:.1f}]  rgb sum {float(rgb.sum()):.4f}", flush=True)


if __name__ == "__main__":
    main()
