"""Tier 4, wiring: the density-against-porosity study's one command (benchmarks/activation_study.py).

What the command runs is checked, not run (the study takes hours): every step parses with the module it calls, every
report it writes is one that ``benchmarks.activation_summary`` reads, the meshes it scores are the lr-1e-2 runs
(found here by their labels, independently of the plan's variant indexes), and every report the plan names is
committed under ``benchmarks/results`` with the seed, scene and variants the plan gives.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import pytest

from benchmarks import activation_study, activation_summary, variants
from benchmarks.files import read_csv

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "benchmarks" / "results"


@pytest.fixture()
def data_root(tmp_path: Path) -> Path:
    """Two scene folders that ``resolve_scene`` accepts: a Blender scene and a real capture."""
    (tmp_path / "lego_200").mkdir()
    (tmp_path / "lego_200" / "transforms_train.json").write_text("{}")
    (tmp_path / "horns").mkdir()
    (tmp_path / "horns" / "transforms.json").write_text("{}")
    return tmp_path


def planned_labels(study: str, only) -> set:
    names = [label for label, _ in variants.STUDIES[study].variants]
    return set(names) if only is None else {names[i] for i in only}


def test_every_variants_step_parses_and_writes_a_report_the_summary_reads(tmp_path: Path, data_root: Path):
    steps = activation_study.commands(tmp_path / "runs", data_root, tmp_path / "out")
    calls = [cmd[3:] for cmd in steps if cmd[2] == "benchmarks.variants"]
    assert len(calls) == len(activation_study.PLAN)
    seen = set()
    for argv, (study, scene, seed, only) in zip(calls, activation_study.PLAN):
        args = variants.build_parser().parse_args(argv)
        assert (args.study, args.scenes, args.seed, args.only) == (study, [scene], seed, None if only is None
                                                                   else list(only))  # fmt: skip
        m = activation_summary.FILE.match(f"{args.prefix}.csv")
        assert m is not None, args.prefix
        assert (bool(m["bf16"]), m["scene"], int(m["seed"])) == (study == "activation_bf16", scene, seed)
        seen.add(args.prefix)
    assert len(seen) == len(calls)  # no two steps write the same report
    assert steps[-1][2] == "benchmarks.activation_summary"


def test_the_meshes_are_the_lr_1e2_runs_of_their_seed(tmp_path: Path, data_root: Path):
    scene, seed, _ = activation_study.MESHES
    study = variants.STUDIES["activation"]
    ns = argparse.Namespace(scenes=[scene], points=study.points, data_root=data_root, eval_views=None,
                            rays_per_batch=None, seed=seed, device="cpu")  # fmt: skip
    want = {label.split(", lr")[0]: spec.run_id for label, spec in variants.specs_for(study, ns)
            if label.endswith(", lr 0.01")}  # fmt: skip
    got = activation_study.mesh_runs(tmp_path, data_root)
    assert [run.name for _, run in got] == list(want.values())
    slugs = {"porosity": "porosity", "density, nerfacto's init": "density_nerfacto_init",
             "density, porosity's init": "density_porosity_init"}
    for (name, _), activation in zip(got, want):
        assert name == f"activation_{scene}_s{seed}_lr0.01_{slugs[activation]}"
        assert (RESULTS / f"mesh_iou_{name}.json").is_file(), f"the plan's mesh result {name} is not committed"


def test_dry_run_prints_every_step_and_runs_none(tmp_path: Path, data_root: Path, capsys):
    rc = activation_study.main(["--dry-run", "--runs-dir", str(tmp_path / "runs"), "--data-root", str(data_root),
                                "--out-dir", str(tmp_path / "out")])  # fmt: skip
    lines = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert len(lines) == len(activation_study.PLAN) + len(activation_study.MESHES[2]) + 1
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("step", activation_study.PLAN, ids=lambda s: activation_study.prefix(*s[:3]))
def test_every_planned_report_is_committed_with_the_plans_settings(step):
    study, scene, seed, only = step
    csv_path = RESULTS / f"{activation_study.prefix(study, scene, seed)}.csv"
    assert csv_path.is_file(), f"{csv_path.name} is in the plan but not committed"
    command = csv_path.read_text().splitlines()[0].removeprefix("# command: ")
    argv = shlex.split(command)
    args = variants.build_parser().parse_args(argv[argv.index("benchmarks.variants") + 1:])
    assert (args.study, args.scenes, args.seed) == (study, [scene], seed)
    labels = {row["notes"].split(";")[0].removeprefix("variant: ") for row in read_csv(csv_path)}
    assert labels == planned_labels(study, only)
