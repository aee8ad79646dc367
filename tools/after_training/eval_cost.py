"""Cost of the after-training outputs in whole-image rendering: the 25 test views of the README run, rendered with
eval_normals on and off, alternating, 2 repeats each; median seconds per view.

Loads the README's run (``outputs/mic/poro-nerfacto/main/config.yml``) from the folder it was trained in,
``$AFTER_TRAINING_WORK`` (default: the current folder), and prints, per setting, the median seconds per view and
each repeat's, then whether the rgb is the same with and without normals (it must be). Run it under the CPU lock (it
renders)::

    AFTER_TRAINING_WORK=. python tools/after_training/eval_cost.py

Results: ``docs/after_training.md`` (the cost of the normals).
"""
import time, statistics, torch
from pathlib import Path
from nerfstudio.utils.eval_utils import eval_setup
import os  # noqa: E402
WORK = Path(os.environ.get("AFTER_TRAINING_WORK", "."))  # the folder the README run and exports were made in
_, pipeline, _, _ = eval_setup((WORK / "outputs/mic/poro-nerfacto/main/config.yml"), test_mode="test")
model = pipeline.model
cams = pipeline.datamanager.eval_dataset.cameras
times = {True: [], False: []}
psnr = {}
for rep in range(2):
    for flag in (True, False):
        model.config.eval_normals = flag
        t0 = time.perf_counter()
        with torch.no_grad():
            outs = [model.get_outputs_for_camera(cams[i:i+1]) for i in range(len(cams))]
        times[flag].append((time.perf_counter() - t0) / len(cams))
        psnr[flag] = [float(o["rgb"].mean()) for o in outs]
        print(flag, "normals" in outs[0], times[flag][-1])
for flag in (True, False):
    print(f"eval_normals={flag}: median {statistics.median(times[flag]):.3f} s/view (runs {[round(t, 3) for t in times[flag]]})")
print("rgb identical with and without:", psnr[True] == psnr[False])
