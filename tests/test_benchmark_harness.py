"""Tier 4, wiring: the benchmark harness trains, evaluates, resumes and skips (a smoke test of its quick mode).

The harness runs in-process for poro-nerfacto only, a handful of iterations on the bundled 100x100 mic scene, with
2 evaluation views. No timing is asserted: the harness measures time, the test checks only what it writes.
Also two worked examples of the report arithmetic (the scoreboard's crossing time, the ablation's winner).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ITERS = (3, 6)  # two evaluation points, a few iterations each: the wiring, not the quality
RAYS = 256  # rays per batch: the fewest that still fill a batch from every image now and then
SMALL_MODEL = (
    ("pipeline.model.num_levels", 4),  # a 4-level hash grid of 2^14 entries up to 128 cells: cheap to set up
    ("pipeline.model.log2_hashmap_size", 14),
    ("pipeline.model.max_res", 128),
    ("pipeline.model.grid_resolution", 32),  # the occupancy grid's first update visits 32^3 cells, not 128^3
    ("pipeline.model.delta0", 0.05),  # ~28 samples per ray instead of ~140: rendering 2 views takes seconds
)  # the harness's wiring does not depend on the model's size; the test's run time does


def load_script(name: str):
    """Import ``benchmarks/<name>.py`` (a script folder, not a package) as module ``name``."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


harness = load_script("harness")


def test_harness_trains_resumes_and_skips(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from poro_nerfstudio.data import BUNDLED_SCENE

    runs, csv_path = tmp_path / "runs", tmp_path / "scoreboard.csv"
    spec = lambda points: harness.RunSpec(  # noqa: E731
        scene=BUNDLED_SCENE, method="poro-nerfacto-mse", points=points, unit="steps", eval_views=2, rays_per_batch=RAYS,
        overrides=SMALL_MODEL,
    )
    # 1) train to the first point; 2) ask for both points: it resumes from the first point's checkpoint.
    first = harness.run_many([spec(ITERS[:1])], runs, csv_path, keep_going=False)
    assert first.errors == {} and first.unevaluated == {} and len(first.rows) == 1
    second = harness.run_many([spec(ITERS)], runs, csv_path, keep_going=False)
    assert second.errors == {} and second.unevaluated == {}

    table = harness.read_csv(csv_path)
    assert list(table[0].keys()) == list(harness.CSV_FIELDS)
    assert [r["step"] for r in table] == [float(i) for i in ITERS]
    assert [r["resumes"] for r in table] == [0.0, 1.0]
    for r in table:
        assert r["run_id"] == spec(ITERS).run_id and r["method"] == "poro-nerfacto-mse"
        assert r["scene"] == "mic_100" and r["resolution"] == "100x100" and r["unit"] == "steps"
        assert r["n_eval_views"] == 2 and r["eval_views"] == "r_0;r_96"  # views 0 and 12 of the 25 (every 8th)
        assert set(harness.parse_per_view(r["per_view_psnr"])) == {"r_0", "r_96"}
        assert 0 < r["psnr"] < 60 and 0 < r["ssim"] <= 1
        assert r["train_time_s"] > 0 and r["train_rays_per_s"] > 0 and r["render_s_per_view"] > 0
        assert r["rays_per_batch"] == RAYS
        assert 0 < r["samples_per_ray"] <= r["marched_samples_per_ray"]
        assert 0 <= r["silhouette_error"] <= 1 and 0 <= r["floater_mass"] <= 1 and r["weight_entropy"] >= 0
        assert math.isfinite(r["train_loss"]) and r["device"] == "cpu" and r["notes"] is None
    assert table[1]["train_time_s"] > table[0]["train_time_s"]
    run_dir = runs / spec(ITERS).run_id
    assert [p.name for p in run_dir.glob("*.ckpt")] == [f"step-{ITERS[-1]:09d}.ckpt"]  # only the last point's

    # 3) the same request again: finished, so no trainer is set up, nothing is trained, and the CSV is unchanged.
    build_config = harness.build_config

    def config_without_setup(*args, **kwargs):
        config = build_config(*args, **kwargs)

        def must_not_set_up(*a, **k):
            raise AssertionError("a finished run must be skipped without setting up a trainer")

        config.setup = must_not_set_up
        return config

    before = csv_path.read_text()
    monkeypatch.setattr(harness, "build_config", config_without_setup)
    again = harness.run_many([spec(ITERS)], runs, csv_path, keep_going=False)
    assert again.errors == {} and again.rows == second.rows
    assert csv_path.read_text() == before
    assert harness.run(spec(ITERS), runs)["status"] == "skipped"

    # 4) a default of the model changes (the run id cannot see it): the finished run is not reported as if it
    # had the new settings, and resuming it to a later point does not mix two models; both stop, naming the field.
    def new_default(*args, **kwargs):
        config = config_without_setup(*args, **kwargs)
        config.pipeline.model.hidden_dim_color = 48
        return config

    monkeypatch.setattr(harness, "build_config", new_default)
    for points in (ITERS, (*ITERS, ITERS[-1] + 3)):
        with pytest.raises(RuntimeError, match=r"hidden_dim_color: 64 then, 48 now.*Delete"):
            harness.run(spec(points), runs)
    assert csv_path.read_text() == before


def test_protocol_views_are_every_8th_of_200():
    from poro_nerfstudio.data import BUNDLED_SCENE

    names = harness.protocol_view_names(BUNDLED_SCENE)  # the bundled test split already holds only these
    assert names == [f"r_{8 * i}" for i in range(25)]
    assert harness.select_views(5, 25) == [0, 5, 10, 15, 20]
    assert harness.select_views(30, 25) == list(range(25))


def test_report_arithmetic_worked_examples():
    scoreboard, ablation = load_script("scoreboard"), load_script("ablation_mle")
    curve = [(60.0, 20.0), (120.0, 26.0)]
    assert scoreboard.time_to_reach(curve, 24.0) == ("at", pytest.approx(100.0))  # 60 + (24 - 20) / 6 * 60
    assert scoreboard.time_to_reach(curve, 19.0) == ("before", 60.0)
    assert scoreboard.time_to_reach(curve, 27.0) == ("never", 120.0)
    assert ablation.winner(25.0, 26.0, "higher") == "MLE" and ablation.winner(0.1, 0.2, "lower") == "MSE"


def test_per_scene_points_views_and_skips(tmp_path: Path):
    # Two scene folders; nerfacto gets 600,1800 s and 3 views everywhere but lego_400 (300 s, 1 view), and the MLE
    # run on lego_400 is skipped. A per-scene setting for a scene not in the list is an error, not silently unused.
    for name in ("lego_200", "lego_400"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "transforms_train.json").write_text("{}")
    parser = argparse.ArgumentParser()
    harness.add_common_arguments(parser, default_points="60,600", methods_help="")
    args = parser.parse_args([
        "--data-root", str(tmp_path), "--scenes", "lego_200", "lego_400",
        "--method-time-points", "nerfacto=600,1800", "lego_400:nerfacto=300",
        "--method-eval-views", "nerfacto=3", "lego_400:nerfacto=1", "--skip", "lego_400:poro-nerfacto-mle",
    ])  # fmt: skip
    specs = harness.specs_from_args(args, ["poro-nerfacto-mse", "poro-nerfacto-mle", "nerfacto"], [], {}, {})
    got = {(s.scene_name, s.method): (s.points, s.eval_views) for s in specs}
    assert got == {
        ("lego_200", "poro-nerfacto-mse"): ((60.0, 600.0), 25),
        ("lego_200", "poro-nerfacto-mle"): ((60.0, 600.0), 25),
        ("lego_200", "nerfacto"): ((600.0, 1800.0), 3),
        ("lego_400", "poro-nerfacto-mse"): ((60.0, 600.0), 25),
        ("lego_400", "nerfacto"): ((300.0,), 1),
    }
    args.method_eval_views = ["mic_200:nerfacto=1"]
    with pytest.raises(SystemExit, match="'mic_200' in a per-scene setting"):
        harness.specs_from_args(args, ["nerfacto"], [], {}, {})


def test_baseline_rows_are_reused_only_when_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # A nerfacto run measured earlier (its folder gone, its rows in a committed CSV) is reported from the CSV when
    # the CSV has every requested point, and trained when it lacks one; poro-nerfacto rows are never reused.
    from poro_nerfstudio.data import BUNDLED_SCENE

    spec = lambda method, points: harness.RunSpec(scene=BUNDLED_SCENE, method=method, points=points,  # noqa: E731
                                                  eval_views=3)  # fmt: skip
    nerfacto, poro = spec("nerfacto", (600.0, 1800.0)), spec("poro-nerfacto-mse", (600.0,))
    old = [
        {**dict.fromkeys(harness.CSV_FIELDS), "run_id": s.run_id, "scene": "mic_100", "resolution": "100x100",
         "method": s.method, "point": p, "unit": "s", "step": 10 * p, "train_time_s": p + 1, "psnr": 20.0,
         "eval_views": "r_0;r_96;r_192", "per_view_psnr": "r_0=19;r_96=20;r_192=21", "commit": "9960937"}
        for s in (nerfacto, poro) for p in s.points
    ]  # fmt: skip
    committed = tmp_path / "committed.csv"
    harness.write_csv(committed, old)
    baselines = harness.baseline_rows_from_csv(committed)
    assert list(baselines) == [nerfacto.run_id]  # the poro-nerfacto rows are not offered for reuse
    assert baselines[nerfacto.run_id][0]["commit"] == "9960937"  # an all-digit commit stays text

    trained, out = [], tmp_path / "out.csv"

    def fake_run(s, runs_dir, on_row=None):  # stands in for training; the CSV must hold the baselines already
        trained.append(s.method)
        assert [r["method"] for r in harness.read_csv(out)] == ["nerfacto", "nerfacto"]
        return {"rows": [], "status": "trained", "skipped_points": []}

    harness.write_csv(out, old[2:])  # a CSV from before, as if a crash had left it: rewritten before any run
    monkeypatch.setattr(harness, "run", fake_run)
    results = harness.run_many([nerfacto, poro], tmp_path / "runs", out, baseline_rows=baselines)
    assert trained == ["poro-nerfacto-mse"]  # nerfacto came from the CSV, poro-nerfacto was (notionally) trained
    assert [(r["method"], r["point"]) for r in results.rows] == [("nerfacto", 600.0), ("nerfacto", 1800.0)]
    assert harness.read_csv(out) == baselines[nerfacto.run_id]  # rewritten as read, commit and all

    trained.clear()
    longer = spec("nerfacto", (600.0, 1800.0, 3600.0))  # same run id, a point the CSV lacks: train it
    assert longer.run_id == nerfacto.run_id
    harness.run_many([longer], tmp_path / "runs", out, baseline_rows=baselines)
    assert trained == ["nerfacto"]
    with pytest.raises(SystemExit, match="no such file"):
        harness.baseline_rows_from_csv(tmp_path / "missing.csv")
