"""Calibrate the cross-epoch appearance model (`sim.effects.EpochModel`) on real two-date pairs.

For every real pair (a, b) of the same ground at two dates, the baseline matchers score
(a, warp(b)) and (a, warp(epoch(a))) through the same flight homographies, so the content
cancels and only the change between the dates is fitted: the model's parameters are searched
(coordinate descent over a grid per knob) until the baselines' AUC@5, AUC@10 and median match
count on the synthetic second date come closest to what they score on the real one. LiteSAM is
scored beside them (`--report`) but left out of the fit on purpose, so the model is not shaped
around the matcher it judges. Then pairs cut from the shipped maps are put through the fitted
model and scored alike: the check that the model, not the Christchurch content, carries the gap.

The real pairs are read from --pairs-dir (default $ORTHONAV_CROSSDATE_DIR) at run time only:
they are evaluation data, never copied and never trained on.

    python -m benchmarks.calibrate_appearance --json runs/bench/calibrate_appearance.json
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.machine import machine_info, write_json
from orthonav import matcher
from orthonav.matcher.training.config import DataConfig, EffectRangesModel
from orthonav.matcher.training.data import load_maps
from orthonav.matcher.training.evaluate import EvalPair, crossdate_pairs, heldout_pairs, score_matcher
from orthonav.nav.errors import ConfigError
from orthonav.nav.rng import rng_for
from orthonav.scenarios.matcher_eval import CROSSDATE_ENV, crossdate_dir_from_env
from orthonav.sim.effects import EpochModel

BASELINES = ("sift", "orb", "aliked-lightglue")
TOLERANCE_AUC = 0.05  # +-5 points of AUC@5 and AUC@10
TOLERANCE_MATCHES = 0.30  # +-30 % of the median match count
FITTED_METRICS = ("auc@5", "auc@10")

# The model at the start of the search: each knob at its grid's middle, the shapes (tone of a
# changed crown, the turn of the shadows, the size of a change patch) as the real pairs show.
START = EpochModel(relief_px=2.0, vehicles_per_mpx=60.0, change_fraction=0.2, patch_px=96.0, phenology=0.5,
                   phenology_tone=0.06, phenology_smooth=0.5, shadow_relight=0.5, shadow_cast=0.5,
                   shadow_offset_px=(6.0, -8.0), s_curve=0.0, resolution=0.7, sharpen=0.0, noise_sigma=3.0)


def _set(*names: str) -> Callable[[EpochModel, float], EpochModel]:
    """A knob that sets the named fields to its value."""
    return lambda model, v: dataclasses.replace(model, **{name: v for name in names})


# knob -> (grid, how it sets the model)
KNOBS: dict[str, tuple[tuple[float, ...], Callable[[EpochModel, float], EpochModel]]] = {
    "relief_px": ((0.0, 1.5, 3.0, 4.5, 6.0, 8.0), _set("relief_px")),
    "change_fraction": ((0.0, 0.2, 0.35, 0.5, 0.7), _set("change_fraction")),
    "vehicles_per_mpx": ((0.0, 60.0, 150.0), _set("vehicles_per_mpx")),
    "phenology": ((0.0, 0.5, 1.0), _set("phenology")),
    "shadows": ((0.0, 0.5, 1.0), _set("shadow_relight", "shadow_cast")),
    "s_curve": ((-0.6, -0.4, -0.2, 0.0, 0.2), _set("s_curve")),
    "resolution": ((1.0, 0.85, 0.7, 0.5), _set("resolution")),
    "sharpen": ((0.0, 0.7, 1.5), _set("sharpen")),
    "noise_sigma": ((0.0, 2.0, 4.0), _set("noise_sigma")),
}


def no_effects() -> EffectRangesModel:
    """Effect ranges with every effect off: the pairs carry the change under test only."""
    return EffectRangesModel(**{f"p_{k}": 0.0 for k in ("color", "photometric", "clouds", "haze", "blur", "noise", "jpeg")})


def pair_config() -> DataConfig:
    """The flight homographies of the real pairs (sim's default heading, tilt, zoom), no effects."""
    return DataConfig(effects0=no_effects(), effects1=no_effects())


def real_pairs(folder: Path, warps: int, seed: int) -> list[EvalPair]:
    cfg = pair_config()
    return [p for k in range(warps) for p in crossdate_pairs(folder, cfg, seed + k)]


def synthetic_pairs(folder: Path, warps: int, seed: int, model: EpochModel | None) -> list[EvalPair]:
    """The real pairs' image 0 and homographies, image 1 = a through the model (None: a itself)."""
    cfg = pair_config()
    out = []
    for k in range(warps):
        def second(a, b, stem, k=k):
            return a if model is None else model.config(1.0).apply(a, rng_for(seed + k, f"epoch/{stem}"))

        out += crossdate_pairs(folder, cfg, seed + k, second=second)
    return out


MAP_PAIR_PX = 320  # a square the shipped maps' hold-out strips give at their own GSD


def map_pairs(n: int, size: int, seed: int, model: EpochModel) -> list[EvalPair]:
    """Held-out pairs from the shipped maps at the maps' own GSD (0.3 m, near the real pairs'
    0.2 m, so the model's pixel sizes mean about the same), image 1 through the model."""
    cfg = pair_config().model_copy(update={"size": size, "gsd_range": (0.3, 0.35)})
    base = heldout_pairs(load_maps(cfg.maps), cfg, n, seed)
    fx = model.config(1.0)
    return [EvalPair(p.name, p.image0, fx.apply(p.image1, rng_for(seed, f"epoch/{p.name}")), p.H, p.source) for p in base]


def score(matchers: dict, pairs: list[EvalPair]) -> dict[str, dict]:
    """Each matcher's summary row on `pairs`, with the median match count."""
    rows = {}
    for name, m in matchers.items():
        sc = score_matcher(m, pairs, name)
        rows[name] = {**sc.summary(), "median_matches": float(np.median(sc.n_matches)) if sc.n_matches else 0.0}
    return rows


def loss(real: dict[str, dict], synth: dict[str, dict], names) -> float:
    """Squared misfit over the fitted matchers, in units of the tolerances (1 = at the edge)."""
    total = 0.0
    for n in names:
        for k in FITTED_METRICS:
            total += ((synth[n][k] - real[n][k]) / TOLERANCE_AUC) ** 2
        r, s = max(real[n]["median_matches"], 1.0), max(synth[n]["median_matches"], 1.0)
        total += (math.log(s / r) / math.log(1.0 + TOLERANCE_MATCHES)) ** 2
    return total


def within(real: dict[str, dict], synth: dict[str, dict], names) -> dict[str, dict[str, bool]]:
    """Per matcher, whether each fitted figure is inside its tolerance."""
    out = {}
    for n in names:
        r = max(real[n]["median_matches"], 1.0)
        out[n] = {**{k: abs(synth[n][k] - real[n][k]) <= TOLERANCE_AUC + 1e-9 for k in FITTED_METRICS},
                  "median_matches": abs(synth[n]["median_matches"] / r - 1.0) <= TOLERANCE_MATCHES + 1e-9}
    return out


def fit(evaluate: Callable[[EpochModel], dict[str, dict]], real: dict[str, dict], names, start: EpochModel,
        knobs: dict, rounds: int, log=print) -> tuple[EpochModel, float, list[dict]]:
    """Coordinate descent: each knob in turn tries its grid, keeping the best (ties keep the
    current value); `rounds` passes. Returns (model, its loss, the history of every try)."""
    cache: dict[EpochModel, float] = {}

    def cost(model: EpochModel) -> float:
        if model not in cache:
            cache[model] = loss(real, evaluate(model), names)
        return cache[model]

    best, best_cost, history = start, cost(start), []
    for r in range(rounds):
        changed = False
        for knob, (grid, setter) in knobs.items():
            for v in grid:
                trial = setter(best, v)
                c = cost(trial)
                history.append({"round": r, "knob": knob, "value": v, "loss": c})
                if c < best_cost - 1e-9:
                    best, best_cost, changed = trial, c, True
            log(f"round {r} {knob}: loss {best_cost:.2f}")
        if not changed:
            break
    return best, best_cost, history


def run(folder: Path, *, warps: int, seed: int, rounds: int, fit_matchers=BASELINES, report=("litesam",),
        map_pairs_n: int = 16, threads: int | None = None, knobs: dict | None = None, start: EpochModel = START,
        log=print) -> dict:
    folder = Path(folder)
    if not sorted(folder.glob("*_a.png")):
        raise ConfigError(f"calibrate_appearance: no NNN_a.png / NNN_b.png pairs in {folder}")
    loaded = {n: matcher.load_for_benchmark(n, None, threads) for n in (*fit_matchers, *report)}
    fitters = {n: loaded[n] for n in fit_matchers}
    t0 = time.perf_counter()
    real_set = real_pairs(folder, warps, seed)
    real = score(loaded, real_set)
    before = score(loaded, synthetic_pairs(folder, warps, seed, None))
    model, cost, history = fit(lambda m: score(fitters, synthetic_pairs(folder, warps, seed, m)), real, fit_matchers,
                               start, knobs or KNOBS, rounds, log)
    after = score(loaded, synthetic_pairs(folder, warps, seed, model))
    maps = score(loaded, map_pairs(map_pairs_n, MAP_PAIR_PX, seed, model)) if map_pairs_n else {}
    return {
        "benchmark": "calibrate_appearance",
        "fitted": dataclasses.asdict(model),
        "loss": {"before": loss(real, before, fit_matchers), "after": cost},
        "rows": {"real": real, "before": before, "after": after, "maps": maps},
        "within": {"after": within(real, after, fit_matchers), **({"maps": within(real, maps, fit_matchers)} if maps else {})},
        "history": history,
        "settings": {"pairs": len(real_set) // warps, "warps": warps, "seed": seed, "rounds": rounds,
                     "fit_matchers": list(fit_matchers), "report_matchers": list(report), "map_pairs": map_pairs_n,
                     "tolerance_auc": TOLERANCE_AUC, "tolerance_matches": TOLERANCE_MATCHES, "threads": threads,
                     "start": dataclasses.asdict(start), "knobs": {k: list(g) for k, (g, _) in (knobs or KNOBS).items()},
                     "wall_s": time.perf_counter() - t0},
    }


def start_from(path: Path) -> EpochModel:
    """The fitted model of an earlier calibration result (to search on from it)."""
    import json

    try:
        fitted = json.loads(Path(path).read_text())["fitted"]
        return EpochModel(**{k: tuple(v) if isinstance(v, list) else v for k, v in fitted.items()})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--start {path}: not a calibration result with 'fitted' parameters ({exc})") from None


def table(result: dict) -> str:
    lines = [f"{'matcher':<18}{'set':<8}{'AUC@3':>8}{'AUC@5':>8}{'AUC@10':>8}{'median matches':>16}"]
    names = list(result["rows"]["real"])
    for n in names:
        for s in ("real", "before", "after", "maps"):
            r = result["rows"][s].get(n)
            if r is None or "error" in r:
                continue
            lines.append(f"{n:<18}{s:<8}{100 * r['auc@3']:8.1f}{100 * r['auc@5']:8.1f}{100 * r['auc@10']:8.1f}"
                         f"{r['median_matches']:16.0f}")
    lines.append(f"loss before {result['loss']['before']:.2f}, after {result['loss']['after']:.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the calibration here")
    ap.add_argument("--pairs-dir", type=Path, default=None, help=f"real NNN_a/NNN_b pairs (default: ${CROSSDATE_ENV})")
    ap.add_argument("--warps", type=int, default=4, help="flight homographies per real pair")
    ap.add_argument("--rounds", type=int, default=2, help="coordinate-descent passes over the knobs")
    ap.add_argument("--map-pairs", type=int, default=16, help="shipped-map pairs for the check (0: none)")
    ap.add_argument("--matchers", default=",".join(BASELINES), help="matchers the model is fitted to")
    ap.add_argument("--report", default="litesam", help="matchers scored beside, left out of the fit")
    ap.add_argument("--start", type=Path, default=None,
                    help="start the search from the fitted parameters of an earlier result JSON (default: START)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    a = ap.parse_args(argv)
    folder = a.pairs_dir or crossdate_dir_from_env()
    if folder is None:
        raise SystemExit(f"calibrate_appearance: set {CROSSDATE_ENV} or --pairs-dir to the folder of real two-date pairs")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    try:
        start = start_from(a.start) if a.start else START
        result = run(folder, warps=a.warps, seed=a.seed, rounds=a.rounds, start=start,
                     fit_matchers=tuple(n for n in a.matchers.split(",") if n),
                     report=tuple(n for n in a.report.split(",") if n), map_pairs_n=a.map_pairs, threads=a.threads,
                     log=lambda m: print(m, file=sys.stderr))
    except ConfigError as exc:
        raise SystemExit(f"calibrate_appearance: {exc}") from None
    result["machine"] = machine_info()
    print(table(result))
    if a.json:
        write_json(a.json, result)
    return result


if __name__ == "__main__":
    main()
