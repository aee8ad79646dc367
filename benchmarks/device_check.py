"""Device check, for a machine with a GPU: the same short runs on CUDA and on the CPU, compared.

For each scene (the bundled one, and horns from ``--data-root``) and each device (``cuda``, ``cpu``): ``ns-train
poro-nerfacto`` for ``--steps`` steps (``--machine.device-type``; the batch follows the device: 4096 rays on CUDA,
2048 on the CPU), then ``ns-eval`` (test PSNR, SSIM), ``ns-render dataset`` of the test split, and one viewer frame
moving and one resting (200 px wide, on a thread of nerfstudio's render-thread class: the viewer's code path). It
times each command and writes ``device_check.md`` with train rays/s, PSNRs and times side by side, and the PSNR
difference per scene (the runs differ by batch and float rounding, so within a few tenths of a dB, not equal).

Never part of the tests or CI. Without CUDA it says so and exits 2, writing nothing.

Usage (from the repo root, on the GPU machine)::

    python -m benchmarks.device_check --work-dir WORK --steps 300 [--data-root ../shared/data]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

from benchmarks import provenance
from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR
from benchmarks.files import write_json, write_text
from benchmarks.reports import markdown_header, markdown_table

BIN = Path(sys.executable).parent
RAYS = {"cuda": 4096, "cpu": 2048}


def run(cmd: List[str], cwd: Path) -> float:
    """Run a command, raise with its output's tail when it fails; its wall time in seconds."""
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{(proc.stdout + proc.stderr)[-3000:]}")
    return time.perf_counter() - start


def viewer_frames(config: Path) -> Dict[str, float]:
    """Seconds for one moving and one resting 200-px viewer frame of the run (after one untimed frame each)."""
    from benchmarks.bench_render import frame_camera, load, on_viewer_thread, render

    pipeline = load(config)
    camera = frame_camera(pipeline, 0, 200).to(pipeline.device)
    times = {}
    for state in ("low_move", "high"):
        on_viewer_thread(lambda: render(pipeline.model, camera), state)
        start = time.perf_counter()
        on_viewer_thread(lambda: render(pipeline.model, camera), state)
        times[state] = time.perf_counter() - start
    return times


def check(scene: str, data: Path, device: str, steps: int, work: Path) -> Dict[str, Any]:
    name = f"{scene}-{device}"
    out = work / name
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    train = [str(BIN / "ns-train"), "poro-nerfacto", "--output-dir", str(out), "--experiment-name", scene,
             "--timestamp", "run", "--vis", "tensorboard", "--machine.device-type", device,
             "--max-num-iterations", str(steps), "--steps-per-save", str(steps), "--train-epochs", "None"]
    if data is not None:
        train += ["--data", str(data)]
    train_s = run(train, out)
    config = out / scene / "poro-nerfacto" / "run" / "config.yml"
    eval_json = out / "eval.json"
    eval_s = run([str(BIN / "ns-eval"), "--load-config", str(config), "--output-path", str(eval_json)], out)
    render_s = run([str(BIN / "ns-render"), "dataset", "--load-config", str(config), "--output-path",
                    str(out / "renders"), "--split", "test"], out)
    results = json.loads(eval_json.read_text())["results"]
    frames = viewer_frames(config)
    return {"scene": scene, "device": device, "steps": steps, "train_s": train_s,
            "train_rays_per_s": steps * RAYS[device] / train_s, "psnr": results["psnr"], "ssim": results["ssim"],
            "eval_s": eval_s, "render_s": render_s, "moving_frame_s": frames["low_move"],
            "resting_frame_s": frames["high"]}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work-dir", type=Path, required=True, help="where the runs go (not committed)")
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "device_check.md")
    args = parser.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("No CUDA device here: the device check compares CUDA with the CPU and needs a GPU. Nothing written.")
        return 2
    facts = provenance.facts()
    rows = []
    for scene, data in (("bundled", None), ("horns", args.data_root / "horns")):
        for device in ("cuda", "cpu"):
            rows.append(check(scene, data, device, args.steps, args.work_dir.resolve()))
            print(json.dumps(rows[-1]), flush=True)
    table = [[r["scene"], r["device"], r["steps"], f"{r['train_s']:.0f}", f"{r['train_rays_per_s']:,.0f}",
              f"{r['psnr']:.2f}", f"{r['ssim']:.3f}", f"{r['eval_s']:.0f}", f"{r['render_s']:.0f}",
              f"{r['moving_frame_s']:.3f}", f"{r['resting_frame_s']:.3f}"] for r in rows]  # fmt: skip
    md = markdown_header("The same short runs on CUDA and on the CPU", provenance.finish(facts),
                         [f"GPU: {torch.cuda.get_device_name(0)}; ns-train poro-nerfacto, {args.steps} steps, the "
                          "batch by device (4096 rays on CUDA, 2048 on the CPU); seconds include each command's start"])
    md += markdown_table(["scene", "device", "steps", "train s", "train rays/s", "PSNR", "SSIM", "ns-eval s",
                          "ns-render s", "moving frame s", "resting frame s"], table)
    for scene in dict.fromkeys(r["scene"] for r in rows):
        cuda, cpu = (next(r for r in rows if r["scene"] == scene and r["device"] == d) for d in ("cuda", "cpu"))
        md += (f"\n{scene}: CUDA - CPU PSNR {cuda['psnr'] - cpu['psnr']:+.2f} dB; train rays/s "
               f"{cuda['train_rays_per_s'] / cpu['train_rays_per_s']:.1f}x the CPU's\n")
    write_text(args.out, md)
    write_json(args.out.with_suffix(".json"), {"command": facts["command"], "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
