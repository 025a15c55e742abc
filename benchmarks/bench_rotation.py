"""Matching under a wrong heading and a wrong scale: homography AUC@3/5/10 of every matcher on
the same held-out pairs, with image 1 turned by 0-180 deg (a heading error) or zoomed 0.5-2x (a
height or focal-length error), nothing else changed.

A real flight brings a heading 20-40 deg wrong (a disturbed magnetometer, a long outage, an
unknown start); SIFT is rotation-invariant by construction, LiteSAM's coarse matching is not.
The NAME+rotN rows run the matcher through `matcher.rotation_search` (N turns of image 0 scored
by the search pass, the best matched in full), as the localizer does with rotation_hypotheses;
the NAME+zoomK rows likewise with K zooms (scale_hypotheses, scale_step) and no turns.

    python -m benchmarks.bench_rotation --json runs/bench/bench_rotation.json [--pairs 24] [--matchers litesam,sift]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from benchmarks.machine import machine_info, write_json
from benchmarks.options import add_matcher_options, matcher_names
from orthonav import matcher
from orthonav.matcher.rotation_search import DEFAULT_ZOOM_STEP, RotationSearch
from orthonav.matcher.training.config import DataConfig
from orthonav.matcher.training.data import load_maps
from orthonav.matcher.training.evaluate import AUC_THRESHOLDS, heldout_pairs, score_matcher, turned_pair
from orthonav.nav.errors import OrthonavError

ROTATIONS_DEG = (0.0, 15.0, 30.0, 45.0, 90.0, 180.0)
SCALES = (0.5, 0.6, 0.8, 1.25, 1.6, 2.0)


def base_pairs(n: int, size: int, seed: int):
    """Held-out pairs with no heading error and no zoom of their own (tilt, shift and sim's
    random effects stay), so each sweep point adds exactly its rotation or scale."""
    cfg = DataConfig(size=size, heading_error_deg=0.0, scale_range=(1.0, 1.0))
    return heldout_pairs(load_maps(cfg.maps), cfg, n, seed)


def sweep_points(rotations, scales) -> list[tuple[float, float]]:
    return [(r, 1.0) for r in rotations] + [(0.0, s) for s in scales if s != 1.0]


def variants(matchers, hypotheses: int, wrapped: tuple[str, ...], zooms: int = 1) -> list[tuple[str, str, int, int]]:
    """(label, matcher name, rotation hypotheses, zooms) of every row group: each matcher as it
    is, and those in `wrapped` also through matcher.rotation_search (labels NAME+rotN, NAME+zoomK)."""
    out = [(name, name, 1, 1) for name in matchers]
    if hypotheses > 1:
        out += [(f"{name}+rot{hypotheses}", name, hypotheses, 1) for name in matchers if name in wrapped]
    if zooms > 1:
        out += [(f"{name}+zoom{zooms}", name, 1, zooms) for name in matchers if name in wrapped]
    return out


def run(matchers, *, pairs: int, size: int, seed: int, threads: int | None, weights: str | None, hypotheses: int = 8,
        wrapped: tuple[str, ...] = ("litesam", "litesam-opt"), rotations=ROTATIONS_DEG, scales=SCALES, zooms: int = 1,
        zoom_step: float = DEFAULT_ZOOM_STEP, log=print) -> dict:
    base = base_pairs(pairs, size, seed)
    points = sweep_points(rotations, scales)
    rows: list[dict] = []
    for label, name, n, k in variants(matchers, hypotheses, wrapped, zooms):
        try:
            m = matcher.load_for_benchmark(name, weights, threads)
        except OrthonavError as exc:
            log(f"{label}: unavailable ({exc})")
            rows.append({"matcher": label, "error": str(exc)})
            continue
        if n > 1 or k > 1:
            m = RotationSearch(m, n, zooms=k, zoom_step=zoom_step)
        for rot, scale in points:
            t0 = time.perf_counter()
            summary = score_matcher(m, [turned_pair(p, rot, scale) for p in base], label).summary()
            rows.append({**summary, "rotation_deg": rot, "scale": scale, "rotation_hypotheses": n, "scale_hypotheses": k})
            log(f"{label:>17} rot {rot:5.0f} scale {scale:4.2f}: AUC@5 {100 * summary['auc@5']:5.1f} "
                f"AUC@10 {100 * summary['auc@10']:5.1f} ({time.perf_counter() - t0:.0f} s)")
    return {"benchmark": "rotation", "rows": rows,
            "settings": {"pairs": pairs, "size": size, "seed": seed, "threads": threads, "weights": weights,
                         "rotation_hypotheses": hypotheses, "scale_hypotheses": zooms, "scale_step": zoom_step,
                         "wrapped": list(wrapped), "rotations_deg": list(rotations),
                         "scales": list(scales), "auc_thresholds_px": list(AUC_THRESHOLDS)}}


def table(result: dict) -> str:
    lines = [f"{'matcher':<18}{'rot':>6}{'scale':>7}" + "".join(f"{'AUC@' + format(t, 'g'):>9}" for t in AUC_THRESHOLDS)]
    for r in result["rows"]:
        if "error" in r:
            lines.append(f"{r['matcher']:<18} unavailable: {r['error']}")
            continue
        aucs = "".join(f"{100 * r[f'auc@{t:g}']:9.1f}" for t in AUC_THRESHOLDS)
        lines.append(f"{r['matcher']:<18}{r['rotation_deg']:6.0f}{r['scale']:7.2f}{aucs}")
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    """AUC@5 against rotation and against scale, one line per matcher."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_s) = plt.subplots(1, 2, figsize=(10, 4))
    names = sorted({r["matcher"] for r in result["rows"] if "error" not in r})
    for name in names:
        rows = [r for r in result["rows"] if r["matcher"] == name and "error" not in r]
        rot = sorted((r["rotation_deg"], r["auc@5"]) for r in rows if r["scale"] == 1.0)
        sc = sorted((r["scale"], r["auc@5"]) for r in rows if r["rotation_deg"] == 0.0)
        ax_r.plot([x for x, _ in rot], [100 * y for _, y in rot], marker="o", label=name)
        ax_s.plot([x for x, _ in sc], [100 * y for _, y in sc], marker="o", label=name)
    ax_r.set(xlabel="rotation of image 1 (deg)", ylabel="AUC@5 (%)", ylim=(0, 100), title="heading error")
    ax_s.set(xlabel="scale of image 1", ylabel="AUC@5 (%)", ylim=(0, 100), xscale="log", title="scale error")
    ax_s.set_xticks(result["settings"]["scales"] + [1.0], labels=[f"{s:g}" for s in result["settings"]["scales"] + [1.0]])
    ax_r.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _floats(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise SystemExit(f"{flag}: expected comma-separated numbers, got {text!r}") from None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write results here (and the plot beside it, .png)")
    add_matcher_options(ap, pairs=24)
    ap.add_argument("--hypotheses", type=int, default=8, help="rotation hypotheses of the NAME+rotN rows (1: none)")
    ap.add_argument("--zooms", type=int, default=3, help="zoom hypotheses of the NAME+zoomK rows (1: none)")
    ap.add_argument("--zoom-step", type=float, default=DEFAULT_ZOOM_STEP, help="ratio between zoom hypotheses")
    ap.add_argument("--rotations", default=",".join(f"{r:g}" for r in ROTATIONS_DEG), help="rotations swept (deg)")
    ap.add_argument("--scales", default=",".join(f"{x:g}" for x in SCALES), help="scales swept (1 is always in)")
    ap.add_argument("--wrapped", default="litesam,litesam-opt", help="matchers also run through the rotation search")
    a = ap.parse_args(argv)
    names = matcher_names(a)
    result = run(names, pairs=a.pairs, size=a.size, seed=a.seed, threads=a.threads, weights=a.weights,
                 hypotheses=a.hypotheses, wrapped=tuple(n for n in a.wrapped.split(",") if n), zooms=a.zooms,
                 zoom_step=a.zoom_step, rotations=_floats(a.rotations, "--rotations"), scales=_floats(a.scales, "--scales"),
                 log=lambda m: print(m, file=sys.stderr))
    result["machine"] = machine_info()
    print(table(result))
    if a.json:
        write_json(a.json, result)
        plot(result, a.json.with_suffix(".png"))
    return result


if __name__ == "__main__":
    main()
