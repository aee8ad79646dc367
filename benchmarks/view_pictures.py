"""Test views of several trained runs side by side, as one picture: the photo, then each run's render, with PSNR.

    python -m benchmarks.view_pictures --run-dirs RUNS/<a> RUNS/<b> --labels "no prior" "prior" --views 0 6 \
        --out benchmarks/results/unseen_prior_corners.png

Each run is a folder the benchmark harness trained (:func:`benchmarks.runs.load_trained`); the views are indices
into the scene's test split (dtu_scan65's 0 and 6 are its images 000000 and 000048, the corners of its camera cap).
Writes the PNG (a row per view: photo, then one column per run, each labelled with its PSNR to the photo; the command
in its ``Command`` text chunk) and a markdown table beside it (``.md``) with the per-view PSNRs and the command.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch

from benchmarks import provenance
from benchmarks.evaluation import load_ground_truth
from benchmarks.files import write_text
from benchmarks.reports import fmt, markdown_header, markdown_table
from benchmarks.runs import load_trained


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10 * torch.log10(((a.float().clamp(0, 1) - b.float().clamp(0, 1)) ** 2).mean()))


def labelled(image: torch.Tensor, text: str):
    """``image`` [H, W, 3] in [0, 1] as a PIL image with ``text`` on a strip above it."""
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    canvas = Image.new("RGB", (w, h + 16), "white")
    canvas.paste(Image.fromarray((image.clamp(0, 1).numpy() * 255).astype(np.uint8)), (0, 16))
    ImageDraw.Draw(canvas).text((3, 2), text, fill="black")
    return canvas


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dirs", type=Path, nargs="+", required=True, help="runs the benchmark harness trained")
    parser.add_argument("--labels", nargs="+", required=True, help="one label per run")
    parser.add_argument("--views", type=int, nargs="+", default=[0], help="test view indices")
    parser.add_argument("--out", type=Path, required=True, help="the PNG to write (its .md beside it)")
    args = parser.parse_args(argv)
    if len(args.labels) != len(args.run_dirs):
        parser.error(f"--labels needs one label per run: {len(args.run_dirs)} runs, {len(args.labels)} labels")
    from PIL import Image

    facts = provenance.facts()
    renders, steps, photos, names = [], [], [], []
    for run_dir in args.run_dirs:
        pipeline, step = load_trained(run_dir)
        model, dataset = pipeline.model, pipeline.datamanager.eval_dataset
        views = []
        for i in args.views:
            with torch.no_grad():
                views.append(model.get_outputs_for_camera(dataset.cameras[i : i + 1].to(model.device))["rgb"].cpu())
            if len(photos) < len(args.views):
                photos.append(load_ground_truth(dataset.image_filenames[i], tuple(views[-1].shape[1::-1]))[0])
                names.append(Path(dataset.image_filenames[i]).stem)
        renders.append(views)
        steps.append(step)
        del pipeline, model
    rows: List[list] = []
    tiles = []
    for v, name in enumerate(names):
        row = [labelled(photos[v], f"photo {name}")]
        values = []
        for r, label in enumerate(args.labels):
            value = psnr(renders[r][v], photos[v])
            values.append(fmt(value))
            row.append(labelled(renders[r][v], f"{label}: {value:.2f} dB"))
        rows.append([name, *values])
        tiles.append(row)
    w, h = tiles[0][0].size
    sheet = Image.new("RGB", (w * len(tiles[0]), h * len(tiles)), "white")
    for y, row in enumerate(tiles):
        for x, tile in enumerate(row):
            sheet.paste(tile, (x * w, y * h))
    from PIL.PngImagePlugin import PngInfo

    args.out.parent.mkdir(parents=True, exist_ok=True)
    info = PngInfo()
    info.add_text("Command", facts["command"])  # as every committed figure names the command that made it
    sheet.save(args.out, pnginfo=info)
    facts = provenance.finish(facts)
    notes = [f"{label}: {provenance.shown_path(d, '--run-dirs')}, step {s}"
             for label, d, s in zip(args.labels, args.run_dirs, steps)]
    text = markdown_header("Test views side by side", facts, notes + [f"picture: {args.out.name}"])
    text += markdown_table(["view", *(f"{label} (dB)" for label in args.labels)], rows)
    write_text(args.out.with_suffix(".md"), text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
