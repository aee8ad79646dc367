"""The report of :mod:`benchmarks.bench_compositing`: its Markdown tables, a verdict computed from the numbers (no
hand-written claims), and its figure.

``sections`` are ``(input kind, size label, rows)``, each row ``{"method", "ms": (median, q1, q3, ratio vs (3)),
"err_w", "err_c", "rel_w"}``; ``scans`` are ``{"total", "method", "ms" (or None: not timed), "err"}``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

from benchmarks.plots import png_metadata
from benchmarks.reports import markdown_header


def fmt_ms(ms) -> str:
    median, q1, q3 = ms[:3]
    return f"{median:.2f} ({q1:.2f}-{q3:.2f})"


def markdown(facts: Dict[str, str], notes: Sequence[str], sections, scans) -> str:
    """The whole report: header (``facts`` and ``notes``), the speed and accuracy table, the scan table, the verdict."""
    lines = [
        markdown_header("Compositing benchmark: log-space porosity vs cumprod, nerfstudio, nerfacc (CPU)", facts, notes),
        "## Speed and accuracy",
        "",
        "| input | size | method | ms fwd+bwd, median (q1-q3) | ratio vs (3) | max abs err w | max abs err C "
        "| max rel err w |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for kind, size, rows in sections:
        for r in rows:
            lines.append(
                f"| {kind} | {size} | {r['method']} | {fmt_ms(r['ms'])} | {r['ms'][3]:.2f} | {r['err_w']:.1e} "
                f"| {r['err_c']:.1e} | {r['rel_w']:.1e} |"
            )
    lines += [
        "",
        "## Packed exclusive scan (`exclusive_cumsum_packed`): speed and precision against the total",
        "",
        "tau ~ U(0, 2) per sample, 4096 rays of random length; error = max |scan - scan64| / (|scan64| + 1), scan64 = "
        "segmented scan of the same values in float64. Timed (fwd+bwd) up to 1e6 samples.",
        "",
        "| samples | method | ms fwd+bwd, median (q1-q3) | max rel err |",
        "|---|---|---|---|",
    ]
    for r in scans:
        ms = fmt_ms(r["ms"]) if r["ms"] else "not timed"
        lines.append(f"| {r['total']} | {r['method']} | {ms} | {r['err']:.1e} |")
    lines += ["", "## Verdict", ""] + verdict(sections, scans) + [""]
    return "\n".join(lines)


def verdict(sections, scans):
    """Plain statements computed from the numbers above (no hand-written claims)."""
    out = []
    cumprod_vs_ns, ours_vs_ns, ours_d_vs_ns, extreme_abs_c, extreme_rel = [], [], [], [], []
    for kind, size, rows in sections:
        speed = {r["method"].split(" [")[0]: 1.0 / r["ms"][3] for r in rows}  # x the speed of (3), paired
        errs = {r["method"].split(" [")[0]: (r["err_w"], r["err_c"], r["rel_w"]) for r in rows}
        ours = next(k for k in speed if k.startswith("(1) ours") and "delta0" in k)
        ours_d = next(k for k in speed if k.startswith("(1) ours") and "with deltas" in k)
        cumprod_vs_ns.append((kind, size, speed["(2) literal cumprod(1 - rho)"]))
        ours_vs_ns.append((kind, size, speed[ours]))
        ours_d_vs_ns.append((kind, size, speed[ours_d]))
        if kind == "extreme":
            extreme_abs_c.append((kind, size, (errs[ours][1], min(e[1] for e in errs.values()))))
            others = [e[2] for k, e in errs.items() if not k.startswith("(1)")]
            extreme_rel.append((errs[ours][2], errs[ours_d][2], min(others)))
        best = [min(e[i] for e in errs.values()) for i in range(3)]
        ours_e = errs[ours]
        out.append(
            f"- {kind}, {size}: ours {speed[ours]:.2f}x the speed of nerfstudio get_weights "
            f"({speed[ours_d]:.2f}x with deltas). Errors ours / best of all: abs w {ours_e[0]:.1e} / {best[0]:.1e}, "
            f"abs C {ours_e[1]:.1e} / {best[1]:.1e}, rel w {ours_e[2]:.1e} / {best[2]:.1e}"
        )
    ours_fast = [f"{k} {s.split(' (')[0]}" for k, s, x in ours_vs_ns if 2.0 <= x]
    out.append(
        "- Ours (log space, delta = delta0) against (3): "
        + ", ".join(f"{k} {s.split(' (')[0]}: {x:.2f}x" for k, s, x in ours_vs_ns)
        + (f"; at least 2x at: {'; '.join(ours_fast)}." if ours_fast else "; below 2x everywhere.")
        + " Slower than (3) anywhere: "
        + (", ".join(f"{k} {s.split(' (')[0]} ({x:.2f}x)" for k, s, x in ours_vs_ns if x < 1.0) or "no")
        + "; with deltas (the step-aware path the model uses): "
        + (", ".join(f"{k} {s.split(' (')[0]} ({x:.2f}x)" for k, s, x in ours_d_vs_ns if x < 1.0) or "no")
        + "."
    )
    holds = [f"{k}, {s}" for k, s, x in cumprod_vs_ns if 2.0 <= x]
    out.append(
        "- The proposal's \"2-3x faster\" (the cumprod of eq. 4 against the exp/cumsum of nerfstudio), here: "
        + ", ".join(f"{k} {s.split(' (')[0]}: {x:.2f}x" for k, s, x in cumprod_vs_ns)
        + (f". It holds (>= 2x) only at: {'; '.join(holds)}." if holds else ". It does not hold at any size measured here.")
    )
    out += _extreme_statement(extreme_abs_c, extreme_rel)
    big = [r for r in scans if r["method"] == "float32_global"]
    seg = [r for r in scans if r["method"] == "segmented"]
    out.append(
        "- Packed scan precision: float32 global scan error "
        + ", ".join(f"{r['err']:.0e} at {r['total']:.0e}" for r in big)
        + "; segmented "
        + ", ".join(f"{r['err']:.0e}" for r in seg)
        + " (independent of the total)."
    )
    return out


def _extreme_statement(extreme_abs_c, extreme_rel):
    """The verdict's line on the extreme inputs, where ours is not the smallest absolute composite error (if so)."""
    extreme_c = [(k, s, e) for k, s, e in extreme_abs_c if e[0] > e[1]]
    if not extreme_c:
        return []
    return [
        "- Extreme inputs, absolute errors: every method sits on float32's representation floor (e.g. a ray with "
        "seven a = -30 samples before an opaque one has T = 1 - 6.6e-13 there, stored as 1; the max abs weight error "
        "is that, for all). Ours is not the smallest absolute composite error ("
        + ", ".join(f"{s.split(' (')[0]}: {e[0]:.1e} vs {e[1]:.1e}" for k, s, e in extreme_c)
        + "): its small weights are right (rho = 9.4e-14 at a = -30), so the rounded-up large weight leaves "
        "acc = 1 + 6.6e-13, while 1 - exp(-sigma delta) methods flush those small weights to 0, which happens to "
        "offset the same rounding. The relative weight error is where the methods differ: at most "
        f"{max(r[0] for r in extreme_rel):.1e} for ours (sigmoid path) and {max(r[1] for r in extreme_rel):.1e} "
        f"(expm1 path), at least {min(r[2] for r in extreme_rel):.1e} for every other method."
    ]


def plot(sections, scans, path: Path, command: Optional[str] = None) -> None:
    """Bars of the speed ratios per input and size; the scan's error against the batch size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(15, 5.5), gridspec_kw=dict(width_ratios=[2.2, 1]))
    groups = [k + "\n" + s.split(" (")[0].replace("batched ", "").replace("packed ", "packed\n") for k, s, _ in sections]

    def key(method: str) -> str:  # packed and batched rows of one method share a bar colour and slot
        return method.split(" [")[0].replace("ours packed", "ours")

    methods = []
    for _, _, rows in sections:
        for r in rows:
            if key(r["method"]) not in methods:
                methods.append(key(r["method"]))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        ratios = []
        for _, _, rows in sections:
            value = next((r["ms"][3] for r in rows if key(r["method"]) == m), float("nan"))
            ratios.append(value)
        ax.bar([g + (i - len(methods) / 2 + 0.5) * width for g in range(len(groups))], ratios, width, label=m)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, fontsize=7)
    ax.set_ylabel("time fwd+bwd / time of (3) nerfstudio get_weights")
    ax.set_title("fwd+bwd time / nerfstudio get_weights, paired median (lower is faster; packed: baselines padded)")
    ax.set_ylim(0, 1.35)
    ax.legend(fontsize=7, ncol=3, loc="upper center")
    for m, style in (("segmented", "o-"), ("float64", "s--"), ("float32_global", "x-")):
        pts = [(r["total"], max(r["err"], 1e-17)) for r in scans if r["method"] == m]
        ax2.loglog(*zip(*pts), style, label=m)
    ax2.set_xlabel("packed samples in the batch")
    ax2.set_ylabel("max relative error of the exclusive scan")
    ax2.set_title("Packed exclusive scan, float32: error vs batch size\n(segmented and float64 coincide)", fontsize=10)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata=png_metadata(command))
    plt.close(fig)


