"""Tier 1, helpers of the browser check ``tools/after_training/viewer_check.py`` (the check itself needs Chromium and
is run by hand, docs/after_training.md): where it starts ``ns-viewer`` for a run, and that it stops waiting for a
server that has exited.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "after_training" / "viewer_check.py"


@pytest.fixture(scope="module")
def viewer_check():
    spec = importlib.util.spec_from_file_location("viewer_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_config(path: Path, output_dir: str) -> Path:
    """A config.yml with the four fields ns-viewer builds its checkpoint folder from, as nerfstudio writes them."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.yml").write_text(
        "!!python/object:types.SimpleNamespace\n"
        "experiment_name: mic\n"
        "method_name: poro-nerfacto\n"
        f"output_dir: !!python/object/apply:pathlib.PosixPath\n- {output_dir}\n"
        "timestamp: main\n"
    )
    return path / "config.yml"


def test_a_relative_output_dir_is_viewed_from_where_it_was_trained(viewer_check, tmp_path):
    config = write_config(tmp_path / "runs" / "out" / "a" / "mic" / "poro-nerfacto" / "main", "out/a")
    root = viewer_check.run_root(config)
    assert root == tmp_path / "runs"
    assert (root / "out/a/mic/poro-nerfacto/main/config.yml").samefile(config)


def test_a_config_named_relative_to_here_is_found_too(viewer_check, tmp_path, monkeypatch):
    write_config(tmp_path / "runs" / "outputs" / "mic" / "poro-nerfacto" / "main", "outputs")
    monkeypatch.chdir(tmp_path / "runs" / "outputs")
    assert viewer_check.run_root(Path("../outputs/mic/poro-nerfacto/main/config.yml")) == tmp_path / "runs"


def test_an_absolute_or_moved_run_is_viewed_from_here(viewer_check, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    absolute = write_config(tmp_path / "x" / "mic" / "poro-nerfacto" / "main", str(tmp_path / "x"))
    assert viewer_check.run_root(absolute) == tmp_path
    moved = write_config(tmp_path / "copied" / "mic" / "poro-nerfacto" / "other", "outputs")  # not outputs/.../main
    assert viewer_check.run_root(moved) == tmp_path


def test_waiting_stops_with_the_log_when_the_server_has_exited(viewer_check, tmp_path):
    (tmp_path / "viewer.log").write_text("Loading latest checkpoint\nNo checkpoint directory found at outputs/...\n")
    server = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    server.wait()
    with pytest.raises(SystemExit, match=r"exited \(3\)[\s\S]*No checkpoint directory found"):
        viewer_check.wait_http("http://127.0.0.1:9/", 5, server, tmp_path)
    with pytest.raises(SystemExit, match=r"exited \(3\)"):
        viewer_check.wait_frame(tmp_path / "frames.jsonl", lambda f: True, 5, server)


def test_a_frame_logged_before_the_server_exited_is_still_found(viewer_check, tmp_path):
    (tmp_path / "frames.jsonl").write_text('{"state": "high", "output": "rgb", "width": 512}\n')
    server = subprocess.Popen([sys.executable, "-c", "pass"])  # a training run that quit once it finished
    server.wait()
    assert viewer_check.wait_frame(tmp_path / "frames.jsonl", lambda f: f["state"] == "high", 5, server)["width"] == 512
