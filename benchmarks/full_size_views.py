"""Full-size test views of a run trained on downscaled images: the upsampled render against every pixel rendered.

    python -m benchmarks.full_size_views --run-dir RUNS/<run> --views 0 3 6

A run that trains at a fraction of its photos' size (``--pipeline.datamanager.train-max-side``) renders a full-size
camera at the training density and upsamples it (``models.training_resolution``). This script renders each test
view both ways (``upsample_finer_cameras`` on and off, main thread, the same checkpoint) and writes, per view: the
seconds of each, their PSNR against the photo, and the PSNR of the upsampled image against the exact one (what the
approximation changes). Writes ``--out`` (default ``benchmarks/results/full_size_views.md``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import List, Optional, Sequence

import torch

from benchmarks import provenance
from benchmarks.cli import DEFAULT_RESULTS_DIR
from benchmarks.evaluation import load_ground_truth
from benchmarks.files import write_text
from benchmarks.reports import fmt, markdown_header, markdown_table
from benchmarks.runs import load_trained


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10 * torch.log10(((a.float().clamp(0, 1) - b.float().clamp(0, 1)) ** 2).mean()))


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dir", type=Path, required=True, help="a run the benchmark harness trained")
    parser.add_argument("--views", type=int, nargs="+", default=[0], help="test view indices")
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "full_size_views.md")
    args = parser.parse_args(argv)
    facts = provenance.facts()
    pipeline, step = load_trained(args.run_dir)
    model, dataset = pipeline.model, pipeline.datamanager.eval_dataset
    rows: List[list] = []
    exact_s, up_s, gaps = [], [], []
    for i in args.views:
        camera = dataset.cameras[i : i + 1].to(model.device)
        gt, _ = load_ground_truth(dataset.image_filenames[i])
        images, seconds = {}, {}
        for on in (True, False):
            model.config.upsample_finer_cameras = on
            t0 = time.perf_counter()
            images[on] = model.get_outputs_for_camera(camera)["rgb"].cpu()
            seconds[on] = time.perf_counter() - t0
        model.config.upsample_finer_cameras = True
        gap = psnr(images[True], images[False])
        exact_s.append(seconds[False])
        up_s.append(seconds[True])
        gaps.append(gap)
        rows.append([Path(dataset.image_filenames[i]).stem, f"{int(camera.width)}x{int(camera.height)}",
                     fmt(seconds[False], 1), fmt(seconds[True], 1), fmt(psnr(images[False], gt)),
                     fmt(psnr(images[True], gt)), fmt(gap)])
    facts = provenance.finish(facts)
    text = markdown_header("Full-size views of a run trained downscaled: upsampled against every pixel", facts, [
        f"run: {provenance.shown_path(args.run_dir, '--run-dir')}, step {step}; main thread, one render each way",
        f"medians: exact {statistics.median(exact_s):.1f} s, upsampled {statistics.median(up_s):.1f} s per view; "
        f"upsampled against exact {statistics.median(gaps):.2f} dB",
    ])
    text += markdown_table(["view", "size", "exact s", "upsampled s", "exact PSNR", "upsampled PSNR",
                            "upsampled vs exact (dB)"], rows)
    write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
