"""Tier 4, wiring: nerfstudio's viewer on poro-nerfacto, without a browser. ``ns-train --vis viewer+tensorboard``
serves the viewer's page while it trains, logs to TensorBoard, and exits on its own when training ends; ``ns-viewer
--load-config`` serves a finished run's page.

What a browser sees (the scene on the canvas, the output types, frame times) is
``tools/after_training/viewer_check.py``'s to check: it needs Chromium and ~2 minutes (docs/after_training.md).
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from tests.test_end_to_end import BIN, RAYS

pytestmark = pytest.mark.slow  # every test here trains or starts processes

STEPS = 300  # ~40 s with the viewer: the page must be polled while training runs, so not a few steps


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_page(port: int, proc: subprocess.Popen, timeout: float = 120.0) -> str:
    """The viewer's page (HTTP 200) once served; fails if ``proc`` exits first or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"{proc.args[0]} exited {proc.returncode} before serving the viewer page:\n{read_log(proc)}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as response:
                if response.status == 200:
                    return response.read().decode(errors="replace")
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    pytest.fail(f"no viewer page on port {port} after {timeout:.0f} s")


def start(cmd: list, log: Path, cwd: Path) -> subprocess.Popen:
    """``cmd`` in ``cwd``, its output to ``log`` (the child holds the file; this process closes its copy)."""
    with open(log, "w") as f:
        proc = subprocess.Popen([str(c) for c in cmd], cwd=cwd, stdout=f, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONWARNINGS="ignore"))  # fmt: skip
    proc.log_path = log
    return proc


def stop(proc: subprocess.Popen) -> None:
    """Kill ``proc`` if it still runs, and reap it."""
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=30)


def read_log(proc: subprocess.Popen) -> str:
    return proc.log_path.read_text(errors="replace")[-4000:]


@pytest.fixture(scope="module")
def trained_with_viewer(tmp_path_factory) -> Path:
    """ns-train poro-nerfacto with --vis viewer+tensorboard, the page fetched while it trains; returns the run dir."""
    out = tmp_path_factory.mktemp("viewer")
    port = free_port()
    proc = start([BIN / "ns-train", "poro-nerfacto", "--output-dir", out, "--experiment-name", "mic", "--timestamp",
                  "run", "--max-num-iterations", STEPS, "--steps-per-save", STEPS,
                  "--pipeline.datamanager.train-num-rays-per-batch", RAYS, "--vis", "viewer+tensorboard",
                  "--viewer.websocket-port", port], out / "train.log", out)  # fmt: skip
    try:
        page = wait_for_page(port, proc)
        assert "<html" in page.lower(), f"the viewer's port answered, but not with its page: {page[:200]!r}"
        (out / "page_served_during_training").write_text(str(proc.poll() is None))
        try:
            rc = proc.wait(timeout=300)  # poro-nerfacto sets --viewer.quit-on-train-completion: no Ctrl-C needed
        except subprocess.TimeoutExpired:
            pytest.fail(f"ns-train --vis viewer did not exit within 300 s of serving its page (waiting for Ctrl-C "
                        f"after the last step?):\n{read_log(proc)}")  # fmt: skip
    finally:
        stop(proc)
    assert rc == 0, f"ns-train --vis viewer+tensorboard exited {rc}:\n{read_log(proc)}"
    return out / "mic" / "poro-nerfacto" / "run"


def test_training_with_the_viewer_serves_its_page_then_exits_when_done(trained_with_viewer: Path):
    """Fails if the viewer's page was not up while training ran (the fixture fetched it before the process ended),
    or if ns-train waited for Ctrl-C after the last step (the fixture's wait would time out) or lost the checkpoint."""
    assert (trained_with_viewer.parents[2] / "page_served_during_training").read_text() == "True"
    assert (trained_with_viewer / "nerfstudio_models" / f"step-{STEPS - 1:09d}.ckpt").is_file()


def test_training_with_the_viewer_still_logs_to_tensorboard(trained_with_viewer: Path):
    """viewer+tensorboard: the TensorBoard half must log the training loss and the model's sample counts."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = sorted(trained_with_viewer.glob("events.out.tfevents.*"))
    assert events, f"no TensorBoard event file in {trained_with_viewer}"
    acc = EventAccumulator(str(events[0]))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert "Train Loss" in tags, sorted(tags)
    assert any("samples_per_ray" in t for t in tags), sorted(tags)
    assert max(e.step for e in acc.Scalars("Train Loss")) >= STEPS // 2


def test_ns_viewer_serves_a_finished_run(trained_with_viewer: Path, tmp_path: Path):
    """ns-viewer loads the run's checkpoint and serves the page; fails if loading the model for the viewer fails
    (the process exits before the page is up)."""
    port = free_port()
    proc = start([BIN / "ns-viewer", "--load-config", trained_with_viewer / "config.yml", "--viewer.websocket-port",
                  port], tmp_path / "viewer.log", trained_with_viewer.parents[2])  # fmt: skip
    try:
        page = wait_for_page(port, proc)
        assert "<html" in page.lower()
        time.sleep(2)
        assert proc.poll() is None, f"ns-viewer exited {proc.returncode} after serving its page:\n{read_log(proc)}"
    finally:
        stop(proc)
