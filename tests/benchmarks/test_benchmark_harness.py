"""Tier 4, wiring: the benchmark harness trains, evaluates, resumes and skips (a smoke test of its quick mode).

The harness runs in-process for poro-nerfacto only, a handful of iterations on the bundled 100x100 mic scene, with
2 evaluation views. No timing is asserted: the harness measures time, the test checks only what it writes.
Also two worked examples of the report arithmetic (the scoreboard's crossing time, the ablation's winner), the
refusal of a run state of an older layout, and the command every committed result file names.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import types
from pathlib import Path

import pytest

from benchmarks import ablation_mle, provenance, runs, scoreboard, sweep
from benchmarks.cli import add_common_arguments, run_commands, specs_from_args
from benchmarks.evaluation import parse_per_view
from benchmarks.files import CSV_FIELDS, read_csv, write_csv
from benchmarks.runs import RunSpec
from benchmarks.scenes import protocol_view_names, select_views
from benchmarks.sweep import baseline_rows_from_csv, run_many

REPO = Path(__file__).resolve().parents[2]
ITERS = (3, 6)  # two evaluation points, a few iterations each: the wiring, not the quality
RAYS = 256  # rays per batch: the fewest that still fill a batch from every image now and then
SMALL_MODEL = (
    ("pipeline.model.num_levels", 4),  # a 4-level hash grid of 2^14 entries up to 128 cells: cheap to set up
    ("pipeline.model.log2_hashmap_size", 14),
    ("pipeline.model.max_res", 128),
    ("pipeline.model.grid_resolution", 32),  # the occupancy grid's first update visits 32^3 cells, not 128^3
    ("pipeline.model.delta0", 0.05),  # ~28 samples per ray instead of ~140: rendering 2 views takes seconds
)  # the harness's wiring does not depend on the model's size; the test's run time does


@pytest.mark.slow
def test_harness_trains_resumes_and_skips(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from poro_nerfstudio.data.dataparsers import BUNDLED_SCENE

    runs_dir, csv_path = tmp_path / "runs", tmp_path / "scoreboard.csv"
    spec = lambda points: RunSpec(  # noqa: E731
        scene=BUNDLED_SCENE, method="poro-nerfacto-mse", points=points, unit="steps", eval_views=2, rays_per_batch=RAYS,
        overrides=SMALL_MODEL,
    )
    # 1) train to the first point; 2) ask for both points: it resumes from the first point's checkpoint.
    first = run_many([spec(ITERS[:1])], runs_dir, csv_path, keep_going=False)
    assert first.errors == {} and first.unevaluated == {} and len(first.rows) == 1
    second = run_many([spec(ITERS)], runs_dir, csv_path, keep_going=False)
    assert second.errors == {} and second.unevaluated == {}

    table = read_csv(csv_path)
    assert list(table[0].keys()) == list(CSV_FIELDS)
    assert [r["step"] for r in table] == [float(i) for i in ITERS]
    assert [r["resumes"] for r in table] == [0.0, 1.0]
    for r in table:
        assert r["run_id"] == spec(ITERS).run_id and r["method"] == "poro-nerfacto-mse"
        assert r["scene"] == "mic_100" and r["resolution"] == "100x100" and r["unit"] == "steps"
        assert r["n_eval_views"] == 2 and r["eval_views"] == "r_0;r_96"  # views 0 and 12 of the 25 (every 8th)
        assert set(parse_per_view(r["per_view_psnr"])) == {"r_0", "r_96"}
        assert 0 < r["psnr"] < 60 and 0 < r["ssim"] <= 1
        assert r["train_time_s"] > 0 and r["train_rays_per_s"] > 0 and r["render_s_per_view"] > 0
        assert r["rays_per_batch"] == RAYS
        assert 0 < r["samples_per_ray"] <= r["marched_samples_per_ray"]
        assert 0 <= r["silhouette_error"] <= 1 and 0 <= r["floater_mass"] <= 1 and r["weight_entropy"] >= 0
        assert math.isfinite(r["train_loss"]) and r["device"] == "cpu" and r["notes"] is None
    assert table[1]["train_time_s"] > table[0]["train_time_s"]
    run_dir = runs_dir / spec(ITERS).run_id
    assert [p.name for p in run_dir.glob("*.ckpt")] == [f"step-{ITERS[-1]:09d}.ckpt"]  # only the last point's
    assert all(r["train_loss_jitter"] is not None and r["train_loss_jitter"] >= 0 for r in table)

    # load_trained (mesh_iou --run-dir) rebuilds the run from its state.json: the same step, and the same test PSNR as its row.
    from benchmarks.evaluation import evaluate
    pipeline, step = runs.load_trained(run_dir)
    assert step == ITERS[-1] and not pipeline.training
    again_metrics = evaluate(pipeline.model, pipeline.datamanager.eval_dataset, [0, 12])
    assert again_metrics["psnr"] == pytest.approx(table[1]["psnr"], abs=1e-3)

    # 3) the same request again: finished, so no trainer is set up, nothing is trained, and the CSV is unchanged.
    build_config = runs.build_config  # the name run() builds its config with

    def config_without_setup(*args, **kwargs):
        config = build_config(*args, **kwargs)

        def must_not_set_up(*a, **k):
            raise AssertionError("a finished run must be skipped without setting up a trainer")

        config.setup = must_not_set_up
        return config

    before = csv_path.read_text()
    monkeypatch.setattr(runs, "build_config", config_without_setup)
    again = run_many([spec(ITERS)], runs_dir, csv_path, keep_going=False)
    assert again.errors == {} and again.rows == second.rows
    assert csv_path.read_text() == before
    assert runs.run(spec(ITERS), runs_dir)["status"] == "skipped"

    # 4) a default of the model changes (the run id cannot see it): the finished run is not reported as if it
    # had the new settings, and resuming it to a later point does not mix two models; both stop, naming the field.
    def new_default(*args, **kwargs):
        config = config_without_setup(*args, **kwargs)
        config.pipeline.model.hidden_dim_color = 48
        return config

    monkeypatch.setattr(runs, "build_config", new_default)
    for points in (ITERS, (*ITERS, ITERS[-1] + 3)):
        with pytest.raises(RuntimeError, match=r"hidden_dim_color: 64 then, 48 now.*Delete"):
            runs.run(spec(points), runs_dir)
    assert csv_path.read_text() == before


def test_protocol_views_are_every_8th_of_200():
    from poro_nerfstudio.data.dataparsers import BUNDLED_SCENE

    names = protocol_view_names(BUNDLED_SCENE)  # the bundled test split already holds only these
    assert names == [f"r_{8 * i}" for i in range(25)]
    assert select_views(5, 25) == [0, 5, 10, 15, 20]
    assert select_views(30, 25) == list(range(25))


def test_report_arithmetic_worked_examples():
    curve = [(60.0, 20.0), (120.0, 26.0)]
    assert scoreboard.time_to_reach(curve, 24.0) == ("at", pytest.approx(100.0))  # 60 + (24 - 20) / 6 * 60
    assert scoreboard.time_to_reach(curve, 19.0) == ("before", 60.0)
    assert scoreboard.time_to_reach(curve, 27.0) == ("never", 120.0)
    assert ablation_mle.winner(25.0, 26.0, "higher") == "MLE" and ablation_mle.winner(0.1, 0.2, "lower") == "MSE"


def test_mle_ablation_compares_the_voxel_fields_runs_with_field_voxel():
    # --field voxel: the comparison reads poro-plenoxels' two runs at their last common point, not poro-nerfacto's.
    metrics = {key: 0.5 for key, *_ in ablation_mle.METRICS}
    row = lambda method, point, psnr: {**metrics, "scene": "lego_200", "method": method, "point": point,  # noqa: E731
                                       "train_time_s": point, "psnr": psnr}  # fmt: skip
    rows = [row("poro-plenoxels-mse", 300.0, 27.0), row("poro-plenoxels-mse", 600.0, 29.0),
            row("poro-plenoxels-mle", 600.0, 28.0), row("poro-nerfacto-mse", 600.0, 31.0)]  # fmt: skip
    name, methods = ablation_mle.FIELDS["voxel"]
    pair, _, wins = ablation_mle.compare_scene(rows, "lego_200", methods)
    assert name == "poro-plenoxels" and pair is not None
    assert [r["method"] for r in pair] == list(methods) and pair[0]["psnr"] == 29.0 and wins["psnr"] == "MSE"
    assert ablation_mle.compare_scene(rows, "lego_200")[0] is None, "poro-nerfacto has no MLE run here"


def test_mle_ablation_meshes_score_each_run_under_the_committed_names(tmp_path: Path):
    """--meshes: one mesh_iou --run-dir command per run of the study, parsed by mesh_iou's own parser, named as the
    committed plenoxels results are (mesh_iou_ablation_mle_plenoxels_lego_200_{mse,mle}.md)."""
    from benchmarks import mesh_iou

    (tmp_path / "lego_200").mkdir()  # a folder resolve_scene accepts as a Blender scene
    (tmp_path / "lego_200" / "transforms_train.json").write_text("{}")
    args = ablation_mle.build_parser().parse_args(["--field", "voxel", "--scenes", "lego_200", "--time-points",
                                                   "60,120,300,600", "--runs-dir", str(tmp_path / "runs"),
                                                   "--data-root", str(tmp_path)])  # fmt: skip
    specs = specs_from_args(args, ablation_mle.FIELDS["voxel"][1], ablation_mle.DEFAULT_SCENES, {}, {})
    cmds = ablation_mle.mesh_commands(specs, "ablation_mle_plenoxels", args.runs_dir, args.data_root, tmp_path)
    names = []
    for cmd, spec in zip(cmds, specs):
        assert cmd[1:3] == ["-m", "benchmarks.mesh_iou"]
        assert Path(cmd[cmd.index("--run-dir") + 1]) == tmp_path / "runs" / spec.run_id
        names.append(cmd[cmd.index("--name") + 1])
        parsed = mesh_iou.build_parser().parse_args(cmd[3:])  # exits on an argument mesh_iou does not take
        assert (parsed.run_dir, parsed.out_dir) == (tmp_path / "runs" / spec.run_id, tmp_path)
    assert names == ["ablation_mle_plenoxels_lego_200_mse", "ablation_mle_plenoxels_lego_200_mle"]
    for name in names:
        assert (REPO / "benchmarks" / "results" / f"mesh_iou_{name}.md").is_file()


def test_per_scene_points_views_and_skips(tmp_path: Path):
    # Two scene folders; nerfacto gets 600,1800 s and 3 views everywhere but lego_400 (300 s, 1 view), and the MLE
    # run on lego_400 is skipped. A per-scene setting for a scene not in the list is an error, not silently unused.
    for name in ("lego_200", "lego_400"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "transforms_train.json").write_text("{}")
    parser = argparse.ArgumentParser()
    add_common_arguments(parser, default_points="60,600", methods_help="")
    args = parser.parse_args([
        "--data-root", str(tmp_path), "--scenes", "lego_200", "lego_400",
        "--method-time-points", "nerfacto=600,1800", "lego_400:nerfacto=300",
        "--method-eval-views", "nerfacto=3", "lego_400:nerfacto=1", "--skip", "lego_400:poro-nerfacto-mle",
    ])  # fmt: skip
    specs = specs_from_args(args, ["poro-nerfacto-mse", "poro-nerfacto-mle", "nerfacto"], [], {}, {})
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
        specs_from_args(args, ["nerfacto"], [], {}, {})


def test_baseline_rows_are_reused_only_when_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # A nerfacto run measured earlier (its folder gone, its rows in a committed CSV) is reported from the CSV when
    # the CSV has every requested point, and trained when it lacks one; poro-nerfacto rows are never reused.
    from poro_nerfstudio.data.dataparsers import BUNDLED_SCENE

    spec = lambda method, points: RunSpec(scene=BUNDLED_SCENE, method=method, points=points,  # noqa: E731
                                          eval_views=3)  # fmt: skip
    nerfacto, poro = spec("nerfacto", (600.0, 1800.0)), spec("poro-nerfacto-mse", (600.0,))
    old = [
        {**dict.fromkeys(CSV_FIELDS), "run_id": s.run_id, "scene": "mic_100", "resolution": "100x100",
         "method": s.method, "point": p, "unit": "s", "step": 10 * p, "train_time_s": p + 1, "psnr": 20.0,
         "eval_views": "r_0;r_96;r_192", "per_view_psnr": "r_0=19;r_96=20;r_192=21", "commit": "9960937"}
        for s in (nerfacto, poro) for p in s.points
    ]  # fmt: skip
    committed = tmp_path / "committed.csv"
    write_csv(committed, old, command="python -m benchmarks.scoreboard --quick")
    assert committed.read_text().splitlines()[0] == "# command: python -m benchmarks.scoreboard --quick"
    baselines = baseline_rows_from_csv(committed)  # the command line is passed over
    assert list(baselines) == [nerfacto.run_id]  # the poro-nerfacto rows are not offered for reuse
    assert baselines[nerfacto.run_id][0]["commit"] == "9960937"  # an all-digit commit stays text

    trained, out = [], tmp_path / "out.csv"

    def fake_run(s, runs_dir, on_row=None):  # stands in for training; the CSV must hold the baselines already
        trained.append(s.method)
        assert [r["method"] for r in read_csv(out)] == ["nerfacto", "nerfacto"]
        return {"rows": [], "status": "trained", "skipped_points": []}

    write_csv(out, old[2:])  # a CSV from before, as if a crash had left it: rewritten before any run
    monkeypatch.setattr(sweep, "run", fake_run)  # the name run_many runs each spec with
    results = run_many([nerfacto, poro], tmp_path / "runs", out, baseline_rows=baselines)
    assert trained == ["poro-nerfacto-mse"]  # nerfacto came from the CSV, poro-nerfacto was (notionally) trained
    assert [(r["method"], r["point"]) for r in results.rows] == [("nerfacto", 600.0), ("nerfacto", 1800.0)]
    assert read_csv(out) == baselines[nerfacto.run_id]  # rewritten as read, commit and all

    trained.clear()
    longer = spec("nerfacto", (600.0, 1800.0, 3600.0))  # same run id, a point the CSV lacks: train it
    assert longer.run_id == nerfacto.run_id
    run_many([longer], tmp_path / "runs", out, baseline_rows=baselines)
    assert trained == ["nerfacto"]
    with pytest.raises(SystemExit, match="no such file"):
        baseline_rows_from_csv(tmp_path / "missing.csv")


def test_a_run_state_of_an_older_layout_is_refused(tmp_path: Path):
    # A state.json from before the harness recorded the model settings (no "model_settings" key) is not converted:
    # the run stops, before building anything, saying to delete the run folder; a sweep records it as failed and
    # leaves its rows out of the CSV.
    from poro_nerfstudio.data.dataparsers import BUNDLED_SCENE

    spec = RunSpec(scene=BUNDLED_SCENE, method="poro-nerfacto-mse", points=(600.0,), eval_views=3)
    run_dir = tmp_path / "runs" / spec.run_id
    run_dir.mkdir(parents=True)
    row = {**dict.fromkeys(CSV_FIELDS), "run_id": spec.run_id, "point": 600.0, "train_time_s": 601.0}
    old = {"run_id": spec.run_id, "fingerprint": spec.fingerprint(), "steps_done": 10, "train_time_s": 601.0,
           "rows": [row], "checkpoint": None, "resumes": 0, "status": "trained", "skipped_points": []}  # fmt: skip
    (run_dir / "state.json").write_text(json.dumps(old))
    with pytest.raises(RuntimeError, match=r"keys missing: \['model_settings'\].*older harness\. Delete .* and rerun"):
        runs.run(spec, tmp_path / "runs")
    results = run_many([spec], tmp_path / "runs", tmp_path / "out.csv")
    assert list(results.errors) == [spec.run_id] and "older harness" in results.errors[spec.run_id]
    assert results.rows == [] and read_csv(tmp_path / "out.csv") == []
    assert json.loads((run_dir / "state.json").read_text()) == old  # refused, not rewritten

    (run_dir / "state.json").write_text(json.dumps({**old, "model_settings": {}, "rows": [{"run_id": spec.run_id}]}))
    with pytest.raises(RuntimeError, match=r"a row's columns are not the CSV columns"):
        runs.run(spec, tmp_path / "runs")


def test_a_changed_model_setting_refuses_the_run_unless_only_the_viewer_reads_it(tmp_path: Path):
    """The run-state check: a setting the viewer alone reads (absent in a run trained before it existed, or another
    value) keeps the run; any other changed setting, or one missing then, refuses it naming the setting."""
    spec = RunSpec(scene=Path("scene"), method="poro-nerfacto-mse", points=(60.0,), eval_views=3)
    now = {"grid_resolution": "64", "viewer_threads": "1", "viewer_preview_step": "None"}
    assert runs.VIEWER_ONLY_SETTINGS == {"viewer_threads", "viewer_preview_step", "viewer_bake_vertices",
                                         "viewer_preview_fps"}  # fmt: skip
    for then in ({"grid_resolution": "64"}, {"grid_resolution": "64", "viewer_threads": "0"}, dict(now)):
        runs._check_model_settings({"model_settings": then}, now, spec, tmp_path)
    for then, name in (({"grid_resolution": "128", "viewer_threads": "1"}, "grid_resolution: 128 then, 64 now"),
                       ({"viewer_threads": "1"}, "grid_resolution: None then, 64 now")):
        with pytest.raises(RuntimeError, match=name):
            runs._check_model_settings({"model_settings": then}, now, spec, tmp_path)


def test_command_line_names_the_module_run_with_python_m(monkeypatch: pytest.MonkeyPatch):
    python = Path(sys.executable).name
    argv = ["/repo/benchmarks/scoreboard.py", "--scenes", "horns", "--prefix", "scoreboard real"]
    main = types.SimpleNamespace(__spec__=types.SimpleNamespace(name="benchmarks.scoreboard"))
    monkeypatch.setitem(sys.modules, "__main__", main)  # as `python -m benchmarks.scoreboard ...` sets it
    assert provenance.command_line(argv) == f"{python} -m benchmarks.scoreboard --scenes horns --prefix 'scoreboard real'"
    monkeypatch.setitem(sys.modules, "__main__", types.SimpleNamespace(__spec__=None))  # a script run by its path
    assert provenance.command_line(["tools/x.py", "--quick"]) == f"{python} tools/x.py --quick"


def test_every_committed_result_names_the_command_that_made_it():
    # Reports in their header line, CSVs in a leading comment, figures in a PNG text chunk, JSON in a key; every
    # command is a `python -m benchmarks.<script>` line (the scripts are a package, run from the repo root).
    from PIL import Image

    results = REPO / "benchmarks" / "results"
    commands = {}
    for path in sorted(results.iterdir()):
        if path.suffix == ".md":
            commands[path.name] = next((line for line in path.read_text().splitlines()
                                        if line.startswith("- command: `")), None)  # fmt: skip
        elif path.suffix == ".csv":
            commands[path.name] = path.read_text().splitlines()[0]
            assert read_csv(path), f"{path.name} reads back as no rows"
        elif path.suffix == ".png":
            commands[path.name] = Image.open(path).text.get("Command")
        elif path.suffix == ".json":
            commands[path.name] = json.loads(path.read_text()).get("command")
        else:
            raise AssertionError(f"{path.name}: a result file of a kind this test does not know")
    missing = sorted(name for name, command in commands.items() if not command or "-m benchmarks." not in command)
    assert missing == [], f"result files without a `python -m benchmarks.<script>` command: {missing}"
    assert len(commands) >= 40  # every committed result was looked at


def test_every_study_override_names_a_real_setting_of_the_method_config():
    """Each variant's dotted path (through dicts such as ``optimizers``) resolves on poro-nerfacto's own config and
    sets the value; a misspelt path fails here rather than an hour into a study."""
    import copy

    from benchmarks import variants
    from benchmarks.methods import set_dotted
    from poro_nerfstudio.method_configs.poro_nerfacto import poro_nerfacto

    for name, study in variants.STUDIES.items():
        for label, overrides in study.variants:
            config = copy.deepcopy(poro_nerfacto.config)
            for dotted, value in overrides:
                set_dotted(config, dotted, value)
                obj = config
                for part in dotted.split("."):
                    obj = obj[part] if isinstance(obj, dict) else getattr(obj, part)
                assert obj == value, (name, label, dotted)
    config = copy.deepcopy(poro_nerfacto.config)
    with pytest.raises(AttributeError, match="no key 'feilds'"):
        set_dotted(config, "optimizers.feilds.optimizer.lr", 1e-3)


def test_loss_jitter_is_the_spread_of_step_to_step_log_ratios():
    """Against numpy on a noisy decreasing curve; a trend alone (a geometric decay) has no jitter; too few finite
    losses give None."""
    import numpy as np

    rng = np.random.default_rng(0)
    curve = 0.05 * np.exp(-np.arange(200) / 80) * np.exp(rng.normal(0, 0.1, 200))
    assert runs.loss_jitter(list(curve)) == pytest.approx(float(np.std(np.diff(np.log(curve)), ddof=1)), rel=1e-9)
    assert runs.loss_jitter(list(0.05 * 0.99 ** np.arange(50))) == pytest.approx(0.0, abs=1e-12)
    assert runs.loss_jitter([0.1, float("nan"), 0.2]) is None


def _constant_colour_psnr_numpy(files, shift: float = 0.0) -> float:
    """Slow twin of evaluation.constant_colour_psnr: numpy float64 from the PNGs, composited on white by hand; the
    colour moved by ``shift`` on every channel when given."""
    import numpy as np
    from PIL import Image

    images = []
    for f in files:
        rgba = np.asarray(Image.open(f).convert("RGBA"), dtype=np.float64) / 255.0
        images.append(rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:]))
    colour = np.concatenate([im.reshape(-1, 3) for im in images]).mean(axis=0) + shift
    return float(np.mean([10 * np.log10(1.0 / np.mean((im - colour) ** 2)) for im in images]))


def test_constant_colour_floor_and_the_view_files_it_reads(tmp_path: Path):
    """eval_view_files maps recorded stems to a Blender scene's test PNGs (in the order given) and a real capture's
    listed files, and names a view the json lacks; constant_colour_psnr equals its numpy twin, and the pooled mean
    colour beats a shifted colour (it is the floor of a model that learned only the mean colour)."""
    from benchmarks.evaluation import constant_colour_psnr
    from benchmarks.scenes import eval_view_files

    scene = REPO / "poro_nerfstudio" / "data" / "scene_data" / "mic_100"
    files = eval_view_files(scene, ["r_16", "r_0"])
    assert files == [scene / "test" / "r_16.png", scene / "test" / "r_0.png"]
    with pytest.raises(ValueError, match="r_3"):
        eval_view_files(scene, ["r_0", "r_3"])
    real = tmp_path / "capture"
    (real / "images").mkdir(parents=True)
    (real / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "images/a.jpg"},
                                                                 {"file_path": "images/b.jpg"}]}))
    assert eval_view_files(real, ["b"]) == [real / "images" / "b.jpg"]
    floor = constant_colour_psnr(files)
    # load_ground_truth composites in float32, hence 1e-6 dB
    assert floor == pytest.approx(_constant_colour_psnr_numpy(files), abs=1e-6)
    assert all(_constant_colour_psnr_numpy(files, shift) < floor for shift in (-0.05, 0.05))


def test_activation_summary_counts_guard_stops_and_worse_runs(tmp_path: Path):
    """Two seeds' reports written by hand: medians and ranges of PSNR, a run stopped by the guard before its first
    row (found through the rebuilt run ids), a run that collapsed to the constant-colour floor (computed
    independently here) and a run that got worse, land in the right rows."""
    import argparse as ap

    from benchmarks import activation_summary
    from benchmarks.scenes import eval_view_files
    from benchmarks.variants import STUDIES, specs_for

    data_root = Path(__file__).resolve().parents[2] / "poro_nerfstudio" / "data" / "scene_data"
    scene = "mic_100"
    assert (data_root / scene).is_dir()
    views = ["r_0", "r_64", "r_128"]
    floor = _constant_colour_psnr_numpy(eval_view_files(data_root / scene, views))
    study = STUDIES["activation"]
    for seed, psnrs in ((1, (20.0, 25.0)), (2, (22.0, 19.0))):
        args = ap.Namespace(scenes=[scene], points=study.points, data_root=data_root, eval_views=None,
                            rays_per_batch=None, device="cpu", seed=seed)
        labelled = specs_for(study, args)
        rows = []
        # porosity at lr 1e-3 and 1e-2 as psnrs; at lr 1e-1 seed 1 ends just under the floor, seed 2 just over it
        at_1e1 = (floor + 3.0, floor - 1e-3) if seed == 1 else (floor + 0.5, floor + 1e-3)
        for (label, spec), curve in zip(labelled[:3], (psnrs, psnrs, at_1e1)):
            for point, psnr in zip((60.0, 120.0), curve):
                rows.append(dict.fromkeys(CSV_FIELDS) | {"run_id": spec.run_id, "scene": scene, "point": point,
                                                         "psnr": psnr, "step": 10 * point, "train_loss_jitter": 0.1 * seed,
                                                         "train_time_s": point + seed, "eval_views": ";".join(views),
                                                         "notes": f"variant: {label}"})
        write_csv(tmp_path / f"activation_{scene}_s{seed}.csv", rows)
        failed = labelled[3].spec if hasattr(labelled[3], "spec") else labelled[3][1]  # density, nerfacto's, 1e-3
        (tmp_path / f"activation_{scene}_s{seed}.md").write_text(
            f"# report\n\n**Failed runs:**\n\n- {failed.run_id}: NonFiniteError: step 5: loss term 'rgb_loss' is nan\n"
        )
    records = activation_summary.collect(tmp_path, data_root)
    assert len(records) == 8
    table = {(r[2], r[3]): r for r in activation_summary.summary_rows(records, (60.0, 120.0))}
    porosity = table[("porosity", "0.001")]
    assert porosity[4] == "2" and porosity[5] == "21.00 [20.00, 22.00]" and porosity[6] == "22.00 [19.00, 25.00]"
    assert porosity[7] == "0 / 0 / 0 / 1"  # seed 2 went from 22 to 19 dB, above the floor
    assert porosity[8] == "0.150"
    assert table[("porosity", "0.1")][7] == "0 / 0 / 1 / 1"  # seed 1 ends under the floor (and 3 dB down)
    assert table[("density, nerfacto's init", "0.001")][7] == "2 / 0 / 0 / 0"
    series = activation_summary._time_series(records, scene, "float32", (60.0, 120.0))
    assert series["porosity, lr 0.001"] == [(61.5, 21.0), (121.5, 22.0)]  # medians of the seeds' seconds and PSNRs
    written = activation_summary.write_summary(records, (60.0, 120.0), tmp_path, dict(
        machine="m", torch="t", command="c", commit="x"))
    assert [p.name for p in written] == ["activation_summary.md", "activation_summary.png"]
    assert f"{scene} {floor:.2f} dB" in written[0].read_text()


def test_run_commands_stops_at_the_first_failure_and_returns_its_status(tmp_path: Path, capsys):
    def touch(name: str) -> list:
        return [sys.executable, "-c", f"open({str(tmp_path / name)!r}, 'w').close()"]

    fail = [sys.executable, "-c", "import sys; sys.exit(3)"]
    assert run_commands([touch("a"), fail, touch("b")]) == 3
    assert (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    assert "step 2 failed (exit 3)" in capsys.readouterr().err
    assert run_commands([touch("c"), fail], dry_run=True) == 0
    assert not (tmp_path / "c").exists()
    assert "[2/2]" in capsys.readouterr().out
