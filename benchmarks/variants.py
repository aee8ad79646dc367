"""Variants: poro-nerfacto with one setting changed at a time, trained side by side through :mod:`benchmarks.runs`.

Each *study* is a list of variants (a label and config overrides) of ``poro-nerfacto-mse`` on its scenes, trained to
the same points and evaluated on the same protocol views (every 8th test view, white background):

``skipping`` (issue #5), at equal **iterations** (``--unit steps``): what empty-space skipping costs in quality and
buys in speed.

=====================  ==============================================================================
variant                settings
=====================  ==============================================================================
skipping (default)     occupancy grid + early termination (the defaults)
grid, no early stop    ``early_stop_eps = 0``: every sample the grid keeps is evaluated with autograd
uniform                ``skip_empty_space = False, early_stop_eps = 0``: every ``delta0`` step in the box
=====================  ==============================================================================

``warmup``, at equal training time on lego_200 to 600 s: how often to update the occupancy grid (both periods
pinned). Before the field has carved out empty space the grid is dense, every step marches ~140 samples per ray, and
with nerfacc's period the grid's next update is 16 steps away.

``real`` (issue #16), at equal training time on the real captures: one setting at a time around the
defaults, for test PSNR on every test image.

``field`` (issue #4), at equal **training time**: the hash grid's and the MLPs' sizes, one at a time around the
defaults (16 levels, 2^17 rows per level, finest resolution 1024, MLP widths 64).

``activation`` (issue #15), at equal training time: the rho head's activation alone, porosity (the default)
against nerfacto's density (``field_activation``), the density at nerfacto's initial scale and at the scale that
starts it where porosity starts (``density_init``), at three learning rates of the field's Adam (1e-3, 1e-2, 1e-1;
the decay's final rate a tenth of each), on lego_200 and horns; one seed per invocation (``--seed``), three seeds
for the study. ``activation_bf16``: the same variants under CPU bfloat16 autocast (``--cpu-bfloat16``).

``mle_schedule`` (issue #15), at equal training time on lego_200 to 600 s: MSE, MLE, MLE with the composite's MSE
beside it as an anchor (``mle_mse_mult`` 100 and 1000), and MSE for the first 1,000 steps then MLE
(``mle_start_step``); weight entropy in the quality table (docs/mle_schedule.md).

``grid_interval`` (issue #37), at equal training time on horns: the occupancy grid updated every 16 steps with the
same decay per training step, against every 4.

``batch`` (issue #37), at equal training time on horns: 4096 rays per step against 2048 at the same learning rate.

``adam_betas`` (issue #37), at equal training time on horns: the field's Adam with instant-ngp's ``beta_2 = 0.99``
against torch's 0.999.

``train_size`` (issue #35), at equal training time on dtu_scan65_full (1600x1200 photos): the training images'
longer side, 800 (the default ``train_max_side``) against 400, scored on full-size test views.

``unseen_prior`` (issue #35), at equal training time on the real captures: the unseen-view prior
(:mod:`poro_nerfstudio.models.unseen_view_prior`) off and at three weights, and with the distortion loss on the
same rays.

``widths``, at equal training time on lego_200 and mic_200 to 600 s: the field study's best change (MLP widths 32)
against 64, both pinned by overrides so that the study does not change meaning when a default does.

Outputs under ``--out-dir`` (``benchmarks/results``), prefix = the study's name (``field_sizes`` for ``field``), each
naming the command that made it: ``.csv`` (the harness's rows, the variant label in ``notes``), ``.md`` (header
facts; a quality table and a speed table) and ``_<scene>.png`` (test PSNR against training time and against
iterations, one line per variant).

Usage::

    python -m benchmarks.variants skipping
    python -m benchmarks.variants field
    ... -m benchmarks.variants field --scenes mic_200 --points 60,120     # other scenes or budgets
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from benchmarks import provenance
from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR, DEFAULT_RUNS_DIR, parse_points, quiet_warnings
from benchmarks.files import write_csv, write_text
from benchmarks.plots import plot_panels
from benchmarks.reports import (
    fmt, markdown_header, markdown_table, print_summary, problems_markdown, protocol_notes, rows_note,
)  # fmt: skip
from benchmarks.runs import RunSpec
from benchmarks.scenes import resolve_scene
from benchmarks.sweep import Results, run_many

METHOD = "poro-nerfacto-mse"
M = "pipeline.model."


@dataclass(frozen=True)
class Study:
    """Variants of poro-nerfacto compared at the same points."""

    variants: Tuple[Tuple[str, Tuple[Tuple[str, Any], ...]], ...]
    """(label, overrides) pairs; the first is the reference the others are compared with."""
    scenes: Tuple[str, ...]
    """Scenes, each trained with every variant; the report has one table per scene."""
    points: str
    unit: str
    rays_per_batch: Optional[int]
    eval_views: int
    question: str
    prefix: str = ""
    """Output file prefix; empty: the study's name."""


FIELD_VARIANTS: Tuple[Tuple[str, Tuple[Tuple[str, Any], ...]], ...] = (
    ("default", ()),
    ("12 levels", ((M + "num_levels", 12),)),
    ("table 2^15", ((M + "log2_hashmap_size", 15),)),
    ("table 2^19", ((M + "log2_hashmap_size", 19),)),
    ("max_res 2048", ((M + "max_res", 2048),)),
    ("MLP widths 32", ((M + "hidden_dim", 32), (M + "hidden_dim_color", 32))),
)
"""The field study's variants; the widths study extends its widths-32 runs."""

ACTIVATIONS: Tuple[Tuple[str, Tuple[Tuple[str, Any], ...]], ...] = (
    ("porosity", ((M + "field_activation", "porosity"),)),
    ("density, nerfacto's init", ((M + "field_activation", "density"), (M + "density_init", "nerfacto"))),
    ("density, porosity's init", ((M + "field_activation", "density"), (M + "density_init", "porosity"))),
)
ACTIVATION_VARIANTS: Tuple[Tuple[str, Tuple[Tuple[str, Any], ...]], ...] = tuple(
    (f"{label}, lr {lr:g}", (
        *overrides,
        ("optimizers.fields.optimizer.lr", lr),
        ("optimizers.fields.scheduler.lr_final", lr / 10),
    ))
    for label, overrides in ACTIVATIONS for lr in (1e-3, 1e-2, 1e-1)
)  # every setting pinned, so that the study means the same whichever is the default
"""The activation study's nine variants: three activations (density at nerfacto's initial scale and at the one
that starts it where porosity starts, ``density_init``) by three learning rates of the field's Adam."""

HORNS_REFERENCE = (M + "unseen_patches", 0)
"""horns' defaults pinned as the unseen-view prior study pinned them, so that that study's run (the same settings and
code) is the reference of the horns studies below, reused by the harness instead of trained again."""


def _horns_study(variants: Tuple[Tuple[str, Tuple[Tuple[str, Any], ...]], ...], question: str) -> Study:
    """A study of horns alone at 300 and 600 s on every test image, the method's own batch: the speed studies of
    issue #37."""
    return Study(variants=variants, scenes=("horns",), points="300,600", unit="s", rays_per_batch=None, eval_views=8,
                 question=question)


STUDIES: Dict[str, Study] = {
    "skipping": Study(
        variants=(
            ("skipping (default)", ()),
            ("grid, no early stop", ((M + "early_stop_eps", 0.0),)),
            ("uniform", ((M + "skip_empty_space", False), (M + "early_stop_eps", 0.0))),
        ),
        scenes=("lego_200",),
        points="500",
        unit="steps",
        rays_per_batch=1024,  # uniform sampling evaluates ~140 samples per ray with autograd: ~1 s per 1024 rays
        eval_views=25,  # uniform sampling renders a 200x200 view in about 10 s: one point, all 25 views
        question="Does empty-space skipping lose quality against uniform sampling at the same iterations?",
    ),
    "warmup": Study(
        variants=(
            ("grid update every 16 steps (nerfacc's)", ((M + "occ_update_every", 16),)),  # both pinned: the study
            # means the same whichever is the default
            ("every 4 steps (the default since this study)", ((M + "occ_update_every", 4),)),
        ),
        scenes=("lego_200",),
        points="30,60,120,300,600",
        unit="s",
        rays_per_batch=None,
        eval_views=13,
        question="The first minute trains at a third of the steady rate while the grid is still dense: does updating "
        "the grid more often shorten it, and does the extra cost of the updates matter by the scoreboard's 10 minutes?",
    ),
    "widths": Study(
        variants=(
            ("MLP widths 64", ((M + "hidden_dim", 64), (M + "hidden_dim_color", 64))),
            *(v for v in FIELD_VARIANTS if v[0] == "MLP widths 32"),
        ),  # both pinned, so that the study means the same whichever width is the default
        scenes=("lego_200", "mic_200"),
        points="120,300,600",
        unit="s",
        rays_per_batch=None,
        eval_views=13,
        question="The field study's most promising change, at the scoreboard's budget and on a second scene: MLP widths "
        "32 against 64, everything else at the defaults. The widths-32 run on lego_200 is the field study's, extended.",
    ),
    "activation": Study(
        variants=ACTIVATION_VARIANTS,
        scenes=("lego_200", "horns"),
        points="60,120",
        unit="s",
        rays_per_batch=None,
        eval_views=8,
        question="Does the porosity activation itself (nothing else changed) train faster or more stably than "
        "nerfacto's density, across learning rates?",
    ),
    "activation_bf16": Study(
        variants=tuple((f"{label}, bf16", (*overrides, ("cpu_bfloat16", True))) for label, overrides in
                       ACTIVATION_VARIANTS),
        scenes=("lego_200", "horns"),
        points="60,120",
        unit="s",
        rays_per_batch=None,
        eval_views=8,
        question="The activation study's variants trained under CPU bfloat16 autocast (--cpu-bfloat16).",
    ),
    "mle_schedule": Study(
        variants=(
            ("MSE", ()),
            ("MLE", ((M + "loss", "mle"),)),
            ("MLE + 100 MSE", ((M + "loss", "mle"), (M + "mle_mse_mult", 100.0))),
            ("MLE + 1000 MSE", ((M + "loss", "mle"), (M + "mle_mse_mult", 1000.0))),
            ("MSE to step 1,000, then MLE", ((M + "loss", "mle"), (M + "mle_start_step", 1000))),
        ),
        scenes=("lego_200",),
        points="120,300,600",
        unit="s",
        rays_per_batch=None,
        eval_views=25,  # the protocol's 25 views, as the MLE ablation and the scoreboard
        question="Is there a training schedule under which the MLE loss reaches MSE's test PSNR (within 1 dB at "
        "600 s) and keeps its lower weight entropy: MSE as an anchor beside MLE, or MSE first and MLE after?",
    ),
    "real": Study(
        variants=(
            ("defaults", ()),
            ("grid update every 8 steps", ((M + "occ_update_every", 8),)),
            ("max_res 512", ((M + "max_res", 512),)),
            ("distortion loss 0.002", ((M + "distortion_loss_mult", 0.002),)),
            ("table 2^19", ((M + "log2_hashmap_size", 19),)),
            ("near plane 0.83", ((M + "near_plane", 0.83),)),  # dtu_scan65: the nearest camera to the focus point
            # less the margin-1 cube's half-size (the default is its distance to the cube, 0.585)
            ("4096 rays per batch", (("pipeline.datamanager.train_num_rays_per_batch", 4096),)),
            ("grid update every 2 steps", ((M + "occ_update_every", 2),)),
            ("max_res 256", ((M + "max_res", 256),)),
            ("cone angle 1/64", ((M + "cone_angle", 1 / 64),)),  # rendering the horns checkpoint so: 1.7x faster
            ("cone angle 1/32", ((M + "cone_angle", 1 / 32),)),
            ("no shell (shell cone angle 0)", ((M + "shell_cone_angle", 0.0),)),  # dtu_scan65: 1/256 to the grid's end
            ("shell cone angle 1/16", ((M + "shell_cone_angle", 1 / 16),)),
            ("budget 96 samples per ray", ((M + "max_samples_per_ray", 96),)),
            # the field's learning rate reaches its final value (1e-3) by the step a 300 s / 600 s run gets to, instead
            # of at step 5,000 (the method config's schedule, which a 300-600 s run meets a sixth to a third of the way)
            ("lr decay over 750 steps", (("optimizers.fields.scheduler.max_steps", 750),)),
            ("lr decay over 1,600 steps", (("optimizers.fields.scheduler.max_steps", 1600),)),
            ("budget 32 samples per ray", ((M + "max_samples_per_ray", 32),)),  # 16-18: coarser, more steps
            ("budget 24 samples per ray", ((M + "max_samples_per_ray", 24),)),
            ("SH degree 2", ((M + "sh_degree", 2),)),  # less view dependence to paint single views with
            ("distortion loss 0.01", ((M + "distortion_loss_mult", 0.01),)),  # 5x the default for unbounded scenes
            ("hash levels faded in over 400 steps", ((M + "hash_anneal_steps", 400),)),  # 20-21: coarse-to-fine
            ("hash levels faded in over 1,000 steps", ((M + "hash_anneal_steps", 1000),)),
        ),
        scenes=("dtu_scan65",),
        points="300",
        unit="s",
        rays_per_batch=None,
        eval_views=8,  # every test image of both real captures (dtu_scan65 has 7)
        question="On the real captures, which one setting, changed from the defaults, raises test PSNR at a fixed "
        "training time: more steps (a grid update every 8 steps instead of 4), a coarser finest hash resolution "
        "(less capacity to paint single views), nerfacto's distortion loss (fewer floaters), a larger hash table, or a "
        "wider cone angle (steps that grow faster with distance: fewer samples per ray)?",
    ),
    "unseen_prior": Study(
        variants=(
            ("no prior", ((M + "unseen_patches", 0),)),  # every variant pinned: the study keeps its meaning
            ("depth smoothness 1, 4 patches", ((M + "unseen_patches", 4), (M + "depth_smoothness_mult", 1.0))),
            ("depth smoothness 10, 4 patches", ((M + "unseen_patches", 4), (M + "depth_smoothness_mult", 10.0))),
            ("depth smoothness 1 + distortion 0.01, 4 patches", (
                (M + "unseen_patches", 4), (M + "depth_smoothness_mult", 1.0), (M + "unseen_distortion_mult", 0.01))),
            ("depth smoothness 30, 4 patches (the default around the subject since this study)", (
                (M + "unseen_patches", 4), (M + "depth_smoothness_mult", 30.0))),
        ),
        scenes=("dtu_scan65", "horns"),
        points="300,600",
        unit="s",
        rays_per_batch=None,
        eval_views=8,  # every test image of both real captures (dtu_scan65 has 7)
        question="Does a prior on views between the training cameras (RegNeRF's depth smoothness on 8x8 patches, in "
        "nerfacto's bounded ray coordinate, and the distortion loss on the same rays) close the gap from the training "
        "views to the test views of the real captures at a fixed training time?",
    ),
    "grid_interval": _horns_study(
        (
            ("grid update every 4 steps (the default)", (HORNS_REFERENCE,)),
            # the same decay per training step: 0.95 per update every 4 steps is 0.95^4 = 0.8145 every 16
            ("every 16 steps, decay 0.8145 per update", ((M + "occ_update_every", 16), (M + "occ_ema_decay", 0.8145))),
        ),
        "The occupancy grid's update evaluates the field at more points than the training step does on an "
        "unbounded capture (46 % of a horns step at 600 s, py-spy): does updating it every 16 steps, with the decay "
        "per training step kept, buy steps without losing quality?",
    ),
    "batch": _horns_study(
        (
            ("2048 rays per batch (the default on a CPU)", (HORNS_REFERENCE,)),
            ("4096 rays per batch", (HORNS_REFERENCE, ("pipeline.datamanager.train_num_rays_per_batch", 4096))),
        ),
        "A step's grid update and optimiser cost the same whatever its batch: do 4096 rays per step, at the "
        "same learning rate, train horns faster than 2048 at equal time?",
    ),
    "adam_betas": _horns_study(
        (
            ("Adam betas 0.9, 0.999 (torch's)", (HORNS_REFERENCE,)),
            ("betas 0.9, 0.99 (instant-ngp's)", (HORNS_REFERENCE, ("optimizers.fields.optimizer.betas", (0.9, 0.99)))),
        ),
        "A hash-table row a step does not touch gets a zero gradient: does Adam's second moment forgetting "
        "10x faster (instant-ngp's beta_2 = 0.99) train faster at equal time?",
    ),
    "train_size": Study(
        variants=(
            ("longer side 800 (default)", ()),
            ("longer side 400", (("pipeline.datamanager.train_max_side", 400),)),
        ),
        scenes=("dtu_scan65_full",),
        points="300,600",
        unit="s",
        rays_per_batch=None,
        eval_views=3,  # full-size views: the upsampled render of an 800x600 run takes ~15-20 s each
        question="A capture as a user brings it (1600x1200 photos): at which training resolution does a fixed "
        "training time give the best PSNR on the full-size test images?",
    ),
    "field": Study(
        variants=FIELD_VARIANTS,
        scenes=("lego_200",),
        points="120",
        unit="s",
        rays_per_batch=None,
        eval_views=13,  # every other protocol view: 25 views would add 20 s per variant
        question="Which hash-grid and MLP sizes give the best test PSNR for a fixed training time?",
        prefix="field_sizes",  # results/field.md is bench_field.py's
    ),
}


def specs_for(study: Study, args: argparse.Namespace) -> List[Tuple[str, RunSpec]]:
    """(label, RunSpec) per scene and variant, scene by scene."""
    rays = args.rays_per_batch if args.rays_per_batch is not None else study.rays_per_batch
    return [
        (label, RunSpec(scene=resolve_scene(scene, args.data_root), method=METHOD, points=parse_points(args.points),
                        unit=study.unit, eval_views=args.eval_views or study.eval_views, rays_per_batch=rays,
                        seed=args.seed, device=args.device, overrides=overrides))
        for scene in args.scenes
        for label, overrides in study.variants
    ]  # fmt: skip

def default_specs(study: Study, scene: str, seed: int, data_root: Path) -> List[Tuple[str, RunSpec]]:
    """:func:`specs_for` one scene and seed at the study's own points, views and batch on the CPU: the runs that
    ``variants STUDY --scenes SCENE --seed SEED`` trains (their run ids find them in a runs folder)."""
    args = argparse.Namespace(scenes=[scene], points=study.points, data_root=data_root, eval_views=None,
                              rays_per_batch=None, seed=seed, device="cpu")  # fmt: skip
    return specs_for(study, args)


def _trained(runs_dir: Path, spec: RunSpec) -> bool:
    """Whether ``spec``'s run has every point already (so reporting it trains nothing)."""
    from benchmarks.runs import read_state

    state = read_state(Path(runs_dir) / spec.run_id)
    done = {float(r["point"]) for r in (state or {}).get("rows", [])}
    return state is not None and all(float(p) in done for p in spec.points)


def labelled_rows(results: Results, labelled: Sequence[Tuple[str, RunSpec]]) -> List[Dict[str, Any]]:
    label_of = {spec.run_id: label for label, spec in labelled}
    rows = []
    for r in results.rows:
        label = label_of[r["run_id"]]
        rows.append(dict(r, variant=label, notes=f"variant: {label}" + (f"; {r['notes']}" if r.get("notes") else "")))
    return rows


def quality_and_speed(rows: Sequence[Dict[str, Any]], labels: Sequence[str]) -> Tuple[str, str]:
    """The two Markdown tables of one scene's rows: quality at every point (with the difference to the first
    variant at the same point), and speed."""
    ref = {float(r["point"]): r for r in rows if r["variant"] == labels[0]}
    quality, speed = [], []
    for label in labels:
        for r in (r for r in rows if r["variant"] == label):
            base = ref.get(float(r["point"]))
            diff = r["psnr"] - base["psnr"] if base is not None and None not in (r["psnr"], base["psnr"]) else None
            quality.append([label, f"{float(r['point']):g}", int(r["step"]), fmt(r["train_time_s"], 1), fmt(r["psnr"]),
                            fmt(diff), fmt(r["ssim"], 4), fmt(r["silhouette_error"], 4), fmt(r["floater_mass"], 4),
                            fmt(r.get("weight_entropy"), 3)])
            useful = (r["useful_samples_per_ray"] / r["samples_per_ray"]
                      if r.get("useful_samples_per_ray") is not None and r["samples_per_ray"] else None)
            speed.append([label, f"{float(r['point']):g}", fmt(r["train_rays_per_s"], 0),
                          fmt(r["render_s_per_view"], 2), fmt(r["marched_samples_per_ray"], 1),
                          fmt(r["samples_per_ray"], 1), fmt(r.get("useful_samples_per_ray"), 2), fmt(useful, 3)])
    q = markdown_table(["variant", "point", "step", "train s", "PSNR", "PSNR - first", "SSIM", "silhouette err",
                        "floater mass", "weight entropy (nats)"], quality)  # fmt: skip
    s = markdown_table(["variant", "point", "train rays/s (since previous point)", "render s/view", "marched/ray",
                        "evaluated/ray", "useful/ray (w > 1e-4)", "useful fraction"], speed)  # fmt: skip
    return q, s


def write_report(name: str, study: Study, labelled, rows, results: Results, out_dir: Path,
                 facts: Dict[str, str]) -> List[Path]:  # fmt: skip
    """``<name>.md`` with a quality and a speed table per scene, and ``<name>_<scene>.png`` per scene."""
    labels = list(dict.fromkeys(label for label, _ in labelled))
    scenes = list(dict.fromkeys(spec.scene_name for _, spec in labelled))
    first = [spec for label, spec in labelled if label == labels[0]]
    settings = "; ".join(f"{label}: " + (", ".join(f"{k.removeprefix(M)}={v}" for k, v in spec.overrides) or "defaults")
                         for label, spec in labelled[: len(labels)])  # fmt: skip
    notes = protocol_notes(first[:1]) + [f"variants: {settings}"] + rows_note(rows)
    md = [markdown_header(f"Variants of poro-nerfacto: {name} study on {', '.join(scenes)}", facts, notes)]
    md.append(f"\n{study.question}\n")
    md.append(problems_markdown(results))
    written = []
    for scene in scenes:
        scene_rows = [r for r in rows if r["scene"] == scene]
        q, s = quality_and_speed(scene_rows, labels)
        md.append(f"\n## {scene}: quality (every evaluated point; PSNR - first: against the first variant at the same "
                  f"point)\n" + q)
        md.append(f"\n## {scene}: speed (evaluated samples: after skipping and early termination; useful: weight above "
                  f"1e-4)\n" + s)
        series = lambda key: {label: [(float(r[key]), r["psnr"]) for r in scene_rows if r["variant"] == label]  # noqa: E731
                              for label in labels}  # fmt: skip
        png = out_dir / f"{name}_{scene}.png"
        plot_panels(png, f"{name} study on {scene}: test PSNR\n{facts['machine']}; torch {facts['torch']}; "
                         f"commit {facts['commit']}",
                    [{"title": "against training time", "ylabel": "PSNR (dB)", "series": series("train_time_s")},
                     {"title": "against iterations", "ylabel": "PSNR (dB)", "series": series("step"),
                      "xlabel": "iterations"}], command=facts["command"])  # fmt: skip
        written.append(png)
    path = out_dir / f"{name}.md"
    write_text(path, "".join(md))
    return [path, *written]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", choices=sorted(STUDIES))
    parser.add_argument("--scenes", nargs="+", default=None,
                        help="scene names under --data-root, or folders (default: the study's)")
    parser.add_argument("--points", default=None, help="comma-separated points (default: the study's)")
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    parser.add_argument("--eval-views", type=int, default=None, help="protocol views (default: the study's)")
    parser.add_argument("--rays-per-batch", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--only", nargs="+", type=int, default=None, metavar="N",
                        help="train only these variants (0 = the first); the others are reported if already trained. "
                        "Lets a long study run a variant at a time, between other jobs")
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_RESULTS_DIR)
    parser.add_argument("--prefix", default=None, help="output file prefix (default: the study's)")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    study = STUDIES[args.study]
    args.scenes = args.scenes or list(study.scenes)
    args.points = args.points or study.points
    quiet_warnings()
    labelled = specs_for(study, args)
    if args.only is not None:
        wanted = {study.variants[i][0] for i in args.only}
        labelled = [(label, spec) for label, spec in labelled
                    if label in wanted or _trained(args.runs_dir, spec)]
    facts = provenance.facts()
    t0 = time.perf_counter()
    prefix = args.prefix or study.prefix or args.study
    csv_path = args.out_dir / f"{prefix}.csv"
    results = run_many([spec for _, spec in labelled], args.runs_dir, csv_path, command=facts["command"])
    rows = labelled_rows(results, labelled)
    write_csv(csv_path, rows, facts["command"])  # the variant label is not a harness column: it goes in "notes"
    written = write_report(prefix, study, labelled, rows, results, args.out_dir, provenance.finish(facts))
    return print_summary(results, [csv_path, *written], time.perf_counter() - t0)


if __name__ == "__main__":
    sys.exit(main())
