"""Measurement: the same 200 px frame rendered on the main thread and on a second Python thread.

nerfstudio's viewer renders on its own thread (``RenderStateMachine``). This renders test camera 0 of a run five
times (after a warm-up) on the main thread, then on a new ``threading.Thread``, then on the main thread again, then on a
new thread that first calls ``torch.set_num_threads(1)``, and on the main thread once more, and prints the median frame
time with the process's minor page faults and user/system CPU seconds per frame (``getrusage``). Results:
``docs/after_training.md``, Viewer. Run it under the CPU lock (it renders)::

    python tools/after_training/thread_penalty.py outputs/mic/poro-nerfacto/main/config.yml
"""

from __future__ import annotations

import resource
import statistics
import sys
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.bench_render import frame_camera, load, render  # noqa: E402


def main() -> None:
    pipe = load(Path(sys.argv[1]))
    model, camera = pipe.model, frame_camera(pipe, 0, 200)

    def frames(n: int = 5) -> str:
        render(model, camera)
        times, before = [], resource.getrusage(resource.RUSAGE_SELF)
        for _ in range(n):
            t0 = time.perf_counter()
            render(model, camera)
            times.append(time.perf_counter() - t0)
        after = resource.getrusage(resource.RUSAGE_SELF)
        return (f"median {statistics.median(times):.3f} s/frame; per frame {(after.ru_minflt - before.ru_minflt) // n} "
                f"minor faults, user {(after.ru_utime - before.ru_utime) / n:.3f} s, system "
                f"{(after.ru_stime - before.ru_stime) / n:.3f} s")  # fmt: skip

    def on_thread(torch_threads: int = 0) -> str:
        out = {}

        def run() -> None:
            if torch_threads:
                torch.set_num_threads(torch_threads)
            out["text"] = frames()

        thread = threading.Thread(target=run)
        thread.start()
        thread.join()
        return out["text"]

    print("main thread:  ", frames(), flush=True)
    print("second thread:", on_thread(), flush=True)
    print("main thread:  ", frames(), flush=True)
    print("second thread, torch.set_num_threads(1) on it:", on_thread(1), flush=True)
    print("main thread:  ", frames(), flush=True)


if __name__ == "__main__":
    main()
