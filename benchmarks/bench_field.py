"""Benchmark: the whole field (hash grid + MLPs) and its encoder at poro-nerfacto's defaults, ours against nerfstudio's.

One training iteration on ``n`` random points in the Blender box with random unit view directions, for
``n = 1e4, 1e5, 1e6``: ``zero_grad -> forward -> backward -> Adam.step`` (lr 1e-2, eps 1e-15, nerfacto's field
optimiser), the backward pass with fixed random cotangents on every output.

- **field**: ours is :class:`poro_nerfstudio.fields.hash_field.PoroField` (both heads: ``logits_and_features`` then
  ``colour_logits`` on every point, i.e. no sample skipped); nerfstudio's is ``NerfactoField`` with
  ``implementation="torch"`` (its torch ``HashEncoding``, torch MLPs, SH of ``(d + 1) / 2``) and the same sizes:
  one hidden layer of 64 in the density MLP, 15 geometry features, two hidden layers of 64 in the colour MLP, 4 SH
  bands, no appearance embedding (poro-nerfacto's default on bounded scenes), no transient or semantic heads.
- **encoder**: ours is :class:`poro_nerfstudio.fields.hash_encoding.HashGridEncoding`, nerfstudio's its torch ``HashEncoding``,
  on points in ``[0, 1]^3``.

Both at poro-nerfacto's defaults (16 levels, 2^17 rows per level, resolutions 16 to 1024, 2 features per level);
the encoder at nerfacto's defaults is in :mod:`benchmarks.bench_encoding`. Ours and nerfstudio's are interleaved repeat by repeat
in one process after a warm-up; the table gives medians, samples per second and the speed-up (nerfstudio's median
over ours). Speed only: the values agree by construction of the tests (``tests/test_encoding.py``), not here.

Usage::

    python -m benchmarks.bench_field      # writes results/field.md
    python -m benchmarks.bench_field --quick --out field.md
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import torch

from benchmarks import bench_encoding, provenance
from benchmarks.cli import DEFAULT_RESULTS_DIR, quiet_warnings
from benchmarks.files import write_text
from benchmarks.reports import markdown_header, markdown_table

BOX = 1.5  # the Blender scene box, [-1.5, 1.5]^3
LR, EPS = 1e-2, 1e-15  # nerfacto's field optimiser: Adam, lr 1e-2, eps 1e-15
SIZES = (10_000, 100_000, 1_000_000)


def poro_defaults() -> Dict[str, int]:
    from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

    c = PoroNerfactoModelConfig()
    return dict(num_levels=c.num_levels, log2_hashmap_size=c.log2_hashmap_size, min_res=c.min_res, max_res=c.max_res,
                features_per_level=c.features_per_level, hidden_dim=c.hidden_dim, geo_feat_dim=c.geo_feat_dim,
                num_layers_color=c.num_layers_color, hidden_dim_color=c.hidden_dim_color, sh_degree=c.sh_degree)


def field_step(impl: str, cfg: Dict[str, int], n: int) -> Callable[[], None]:
    """A closure running one training iteration of the whole field on ``n`` fixed random samples."""
    g = torch.Generator().manual_seed(0)
    aabb = torch.tensor([[-BOX] * 3, [BOX] * 3])
    positions = (torch.rand(n, 3, generator=g) * 2 - 1) * BOX
    directions = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    g_logit, g_colour = torch.randn(n, generator=g), torch.randn(n, 3, generator=g)
    if impl == "ours":
        from poro_nerfstudio.fields.hash_field import PoroField

        field = PoroField(aabb=aabb, **cfg)

        def outputs() -> Tuple[torch.Tensor, torch.Tensor]:
            logits, features = field.logits_and_features(positions)
            return logits, field.colour_logits(features, directions)
    else:
        from nerfstudio.cameras.rays import Frustums, RaySamples
        from nerfstudio.field_components.field_heads import FieldHeadNames
        from nerfstudio.fields.nerfacto_field import NerfactoField

        field = NerfactoField(
            aabb=aabb, num_images=1, num_layers=2, hidden_dim=cfg["hidden_dim"], geo_feat_dim=cfg["geo_feat_dim"],
            num_levels=cfg["num_levels"], base_res=cfg["min_res"], max_res=cfg["max_res"],
            log2_hashmap_size=cfg["log2_hashmap_size"], num_layers_color=cfg["num_layers_color"] + 1,
            features_per_level=cfg["features_per_level"], hidden_dim_color=cfg["hidden_dim_color"],
            appearance_embedding_dim=0, implementation="torch",
        )  # fmt: skip  (nerfstudio's num_layers counts the output layer: 2 = one hidden layer, as ours)
        zeros = torch.zeros(n, 1)
        samples = RaySamples(
            frustums=Frustums(origins=positions, directions=directions, starts=zeros, ends=zeros, pixel_area=zeros + 1),
            camera_indices=torch.zeros(n, 1, dtype=torch.long),
        )

        def outputs() -> Tuple[torch.Tensor, torch.Tensor]:
            out = field(samples)
            return out[FieldHeadNames.DENSITY][..., 0], out[FieldHeadNames.RGB]

    field.train()
    opt = torch.optim.Adam(field.parameters(), lr=LR, eps=EPS)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        a, c = outputs()
        ((a * g_logit).sum() + (c * g_colour).sum()).backward()
        opt.step()

    return step


def side_by_side(make: Callable, cfg: Dict[str, int], n: int, repeats: int) -> Dict[str, float]:
    """Median seconds of one iteration, ours and nerfstudio's interleaved, after one warm-up each."""
    steps = {impl: make(impl, cfg, n) for impl in ("ours", "nerfstudio")}
    for step in steps.values():
        step()
    times: Dict[str, List[float]] = {impl: [] for impl in steps}
    for _ in range(repeats):
        for impl, step in steps.items():
            t0 = time.perf_counter()
            step()
            times[impl].append(time.perf_counter() - t0)
    return {impl: statistics.median(ts) for impl, ts in times.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1e4 points only, 1 repeat")
    parser.add_argument("--repeats", type=int, default=5, help="timed iterations per implementation (1e6: 1)")
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "field.md")
    args = parser.parse_args()
    quiet_warnings()
    cfg = poro_defaults()
    facts = provenance.facts()
    sizes = SIZES[:1] if args.quick else SIZES
    body = []
    enc_cfg = bench_encoding.Config(cfg["num_levels"], cfg["log2_hashmap_size"], cfg["max_res"], cfg["min_res"],
                                    cfg["features_per_level"])  # fmt: skip
    for what in ("field", "encoder"):
        for n in sizes:
            repeats = 1 if args.quick else (1 if n >= 1_000_000 else args.repeats)
            if what == "field":
                t = side_by_side(field_step, cfg, n, repeats)
            else:  # bench_encoding's runner: the same iteration, points in [0, 1]^3, one warm-up, interleaved
                t = {impl: r["full_ms"] / 1e3 for impl, r in bench_encoding.side_by_side(enc_cfg, n, repeats).items()
                     if impl != "rows"}  # fmt: skip
            print(f"{what} n={n}: ours {t['ours'] * 1e3:.0f} ms, nerfstudio {t['nerfstudio'] * 1e3:.0f} ms", flush=True)
            for impl in ("ours", "nerfstudio"):
                speedup = f"**{t['nerfstudio'] / t['ours']:.1f}x**" if impl == "ours" else "1"
                body.append([what, f"{n:,}", impl, f"{t[impl] * 1e3:.0f}", f"{n / t[impl] / 1e3:,.0f}k", speedup,
                             repeats])  # fmt: skip
    sizes_note = ", ".join(f"{k}={v}" for k, v in cfg.items())
    md = markdown_header(
        "Whole field and encoder at poro-nerfacto's defaults: ours vs nerfstudio's torch path (CPU)",
        provenance.finish(facts),
        [f"poro-nerfacto defaults: {sizes_note}", "timing: one fwd+bwd+Adam iteration, median of the timed repeats "
         "after one warm-up, ours and nerfstudio's interleaved; speed-up = nerfstudio's median / ours",
         "field: PoroField (both heads on every sample) vs NerfactoField(implementation='torch') of the same sizes, "
         "no appearance embedding; encoder: HashGridEncoding vs nerfstudio's torch HashEncoding"],
    )  # fmt: skip
    md += markdown_table(["what", "samples", "implementation", "fwd+bwd+Adam ms", "samples/s", "speed-up",
                          "timed repeats"], body)  # fmt: skip
    write_text(args.out, md)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
