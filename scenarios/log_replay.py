"""Replay an imported autopilot log: our estimator on a real flight's IMU, baro and heading, with
its GPS cut in chosen windows and scored against the GPS that was cut.

`orthonav import-log FLIGHT --out DIR` records every message of the log (all GPS fixes kept) and
the replay settings (`LogReplaySettings`: the GPS-denied windows, the IMU noise assumed, the
estimator) in DIR/flight.mcap; `orthonav replay DIR/flight.mcap --out R` runs them, and
`--set estimator.x=...`, `--set gps_denied=[[a, b]]` or `--set imu.preset=...` change them. This
is fusion tuning on real flights: how far the estimator drifts through an outage on this
autopilot's sensors, and whether its covariance says so.

What is scored: at each GPS fix of the log, the estimate (once initialised) against that fix;
the headline figures over the fixes inside the denied windows (or all of them without a window),
NEES with the fix's own covariance added (the reference is a GPS, not the truth). There is no
camera, so inside a window the estimate is IMU + baro + heading alone.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import field_validator

from orthonav.logs.reader import Flight
from orthonav.logs.tlog_import import ImportedLog, import_log, write_mcap
from orthonav.logs.tum import TumTrajectory, write_tum
from orthonav.nav.errors import LogError, OrthonavError
from orthonav.nav.estimators import GpsInit, earth_rate_ned, make_estimator
from orthonav.nav.messages import BaroSample, GpsFix, HeadingSample, ImuSample
from orthonav.nav.metrics import denial_growth
from orthonav.scenarios.loader import validate_tables
from orthonav.scenarios.report import error_figures, in_windows, plot_error_series, write_metrics_json
from orthonav.scenarios.schema import Estimator, GpsDenial, Imu, Section, Window

SETTINGS_KEY = "replay"  # the recording's run metadata: LogReplaySettings as imported
# No camera fixes arrive late here; the GPS of a real log is stamped at its own time.
LOG_LATENCY_S = 0.5
_MEASUREMENTS = (ImuSample, GpsFix, BaroSample, HeadingSample)


class LogReplaySettings(Section):
    """What the replay of an imported log runs: the GPS-denied windows (s from the log's first
    sample, [t_start, t_end), `inf` = to the end), the IMU noise the estimator assumes (a preset
    of nav.imu_model or the Kalibr figures of the log's IMU) and the estimator (a scenario's
    [estimator] table; it starts from the log's GPS)."""

    gps_denied: list[Window] = []
    imu: Imu = Imu()
    estimator: Estimator = Estimator()

    @field_validator("gps_denied")
    @classmethod
    def _windows(cls, v):
        GpsDenial(windows=v)  # ordered, non-overlapping, t_start >= 0
        return v

    @field_validator("estimator")
    @classmethod
    def _gps_start(cls, v: Estimator):
        if v.init != "gps":
            raise ValueError("init: a log replay starts from the log's GPS (init = 'gps'); a prior needs a truth to draw from")
        return v


def ready_windows(windows: list, messages: list) -> list[list[float]]:
    """Windows for the recording's metadata (JSON has no `inf`): an open end becomes just past
    the log's last message."""
    end = max((x.t for x in messages), default=0.0) + 1.0
    return [[float(a), float(min(b, end))] for a, b in windows]


def import_for_replay(log: str | Path, out: str | Path, gps_denied=(), *, imu_preset: str | None = None,
                      imu_instance: int = 0, recover: bool = False) -> ImportedLog:
    """What `orthonav import-log` does: read an autopilot log (every GPS fix kept) and record it
    at `out` with the replay settings (the windows, as START/END pairs in s; the IMU preset)."""
    settings = validate_tables(LogReplaySettings, {"gps_denied": [list(w) for w in gps_denied],
                                                   **({"imu": {"preset": imu_preset}} if imu_preset else {})},
                               source="import-log settings")
    imported = import_log(log, imu_instance=imu_instance, recover=recover)
    meta = {SETTINGS_KEY: {**settings.model_dump(mode="json", exclude={"gps_denied"}),
                           "gps_denied": ready_windows(settings.gps_denied, imported.messages())}}
    write_mcap(imported, out, metadata=meta)
    return imported


def is_imported(flight: Flight) -> bool:
    """A recording written by `orthonav import-log` (it holds the log's source, not a scenario)."""
    return "scenario" not in flight.run and SETTINGS_KEY in flight.run


def replay_settings(flight: Flight, overrides=()) -> LogReplaySettings:
    """The settings recorded at import with `--set` overrides applied; ScenarioError naming the key."""
    return validate_tables(LogReplaySettings, flight.run.get(SETTINGS_KEY, {}), source=f"{flight.path} (replay settings)",
                           overrides=overrides)


@dataclass
class LogReplayResult:
    """The estimate sampled at each GPS fix of the log (NaN before it is initialised)."""

    flight: Flight
    settings: LogReplaySettings
    status: str
    reason: str
    t: np.ndarray
    reference: np.ndarray
    reference_cov: np.ndarray
    estimate: np.ndarray
    estimate_cov: np.ndarray
    estimate_attitude: np.ndarray
    denial: list[tuple[float, float]]
    t_end: float
    wall_s: float
    counts: dict[str, int] = field(default_factory=dict)
    estimator_log: dict = field(default_factory=dict)


def replay_log(flight: Flight, settings: LogReplaySettings) -> LogReplayResult:
    """Run the estimator over the log's measurements in time order, GPS withheld inside the windows."""
    if not flight.imu:
        raise LogError(f"{flight.path}: the recording holds no IMU samples (/nav/imu): nothing to replay the estimator on")
    if not flight.gps:
        raise LogError(f"{flight.path}: the recording holds no GPS fixes (/nav/gps): the estimator cannot start and "
                       "there is nothing to score against")
    e, frame = settings.estimator, flight.frame
    rate = earth_rate_ned(frame.lat0_deg) if e.earth_rate else (0.0, 0.0, 0.0)
    latency = e.max_latency_s if e.max_latency_s is not None else LOG_LATENCY_S
    config = e.config(settings.imu.imu_noise(), e.gps_init.build(GpsInit), latency, rate)
    est = make_estimator(e.name, config, e.gtsam_config())
    messages = sorted((x for x in flight.timeline if isinstance(x, _MEASUREMENTS)), key=lambda x: x.t)
    t_end = messages[-1].t
    denial = [(a, min(b, t_end + 1e-6)) for a, b in settings.gps_denied if a <= t_end]
    counts: Counter = Counter()
    rows, status, reason = [], "completed", ""
    start = time.perf_counter()
    try:
        for msg in messages:
            if isinstance(msg, GpsFix):
                rows.append((msg, est.estimate(msg.t) if est.initialized else None))
                if in_windows(np.array([msg.t]), denial)[0]:
                    counts["gps_withheld"] += 1
                    continue
            est.push(msg)
            counts[type(msg).__name__] += 1
            if est.failed is not None:
                status, reason = "solver_failed", est.failed
                break
    except KeyboardInterrupt as exc:  # scored up to here, like an interrupted run
        status, reason = "interrupted", f"interrupted by {'SIGTERM' if str(exc) == 'SIGTERM' else 'Ctrl-C'}"
    except OrthonavError as exc:
        status, reason = "solver_failed", f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - start
    if flight.truncated and status == "completed":
        status, reason = "truncated", flight.problem or "the recording is truncated"
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
    return LogReplayResult(
        flight, settings, status, reason, t=np.array([g.t for g, _ in rows]),
        reference=np.array([g.position_ned for g, _ in rows]).reshape(-1, 3),
        reference_cov=np.array([g.cov_position for g, _ in rows]).reshape(-1, 3, 3),
        estimate=np.array([x.position_ned if x is not None else nan3 for _, x in rows]).reshape(-1, 3),
        estimate_cov=np.array([x.covariance[:3, :3] if x is not None else nan33 for _, x in rows]).reshape(-1, 3, 3),
        estimate_attitude=np.array([x.attitude if x is not None else np.full(4, np.nan) for _, x in rows]).reshape(-1, 4),
        denial=denial, t_end=t_end, wall_s=wall, counts=dict(sorted(counts.items())), estimator_log=est.log.summary())


def _scored(r: LogReplayResult) -> tuple[np.ndarray, str]:
    """The GPS epochs scored (inside the windows, or all without one) where the estimate exists."""
    mask = in_windows(r.t, r.denial) if r.denial else np.ones(len(r.t), bool)
    return mask & np.isfinite(r.estimate).all(1), "gps_denied" if r.denial else "whole_log"


def log_metrics(r: LogReplayResult) -> dict:
    """metrics.json of a log replay (see the module docstring for what is scored)."""
    ok, scored = _scored(r)
    figures = error_figures(r.estimate, r.estimate_cov + r.reference_cov, r.reference, ok)
    growth = None
    first = in_windows(r.t, r.denial[:1]) & ok if r.denial else np.zeros(0, bool)
    if first.sum() >= 2:
        growth = denial_growth(r.t[first], r.estimate[first], r.reference[first], r.denial[0]).growth_rate_mps
    source = r.flight.run.get("source", {})
    return {
        "log": source.get("path"), "kind": source.get("kind"), "status": r.status, "reason": r.reason,
        "reference": "the log's GPS fixes (" + str(r.flight.run.get("import_notes", {}).get("gps_source", "GPS")) + ")",
        "estimator": r.settings.estimator.name, "imu_noise": r.settings.imu.preset_name if r.settings.imu.noise is None
        else "explicit", "gps_denied": [list(w) for w in r.denial], "duration_s": r.t_end, "scored_over": scored,
        "n_epochs": int(ok.sum()), **figures, "nees_note": "against the GPS: its covariance is added to the estimate's",
        "drift_rate_mps": growth, "counts": r.counts, "estimator_log": r.estimator_log,
        "realtime_factor": r.t_end / r.wall_s if r.wall_s > 0 else math.inf, "wall_s": r.wall_s,
        "tum": {"estimate": "estimate.tum", "truth": "truth.tum", "epochs": int(ok.sum()), "scored_over": scored,
                "truth_attitude": "not in the reference (identity quaternions)",
                "rmse_h_m": "evo_ape tum truth.tum estimate.tum --project_to_plane xy"},
        "heights": "as the log gives them (see the import notes); no geoid model",
    }


def write_log_outputs(r: LogReplayResult, out_dir: str | Path) -> dict:
    """metrics.json, report.md, error.png and estimate.tum/truth.tum (the scored epochs) in `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = log_metrics(r)
    ok, _ = _scored(r)
    ok &= np.isfinite(r.estimate_attitude).all(1)
    identity = np.tile([1.0, 0.0, 0.0, 0.0], (int(ok.sum()), 1))
    write_tum(out / "estimate.tum", TumTrajectory(r.t[ok], r.estimate[ok], r.estimate_attitude[ok]))
    write_tum(out / "truth.tum", TumTrajectory(r.t[ok], r.reference[ok], identity))
    write_metrics_json(metrics, out)
    err = np.linalg.norm((r.estimate - r.reference)[:, :2], axis=1)
    name = Path(str(metrics["log"] or r.flight.path)).name
    if len(r.t):
        plot_error_series(r.t, err, r.estimate_cov, r.denial, f"{name}: horizontal error against its GPS ({r.status})",
                          out / "error.png")
    (out / "report.md").write_text(log_report(r, metrics))
    return metrics


def _fmt(v, unit: str = "") -> str:
    return "–" if v is None else f"{v:.2f}{unit}"


def log_report(r: LogReplayResult, metrics: dict) -> str:
    windows = ", ".join(f"{a:g}–{b:g} s" for a, b in r.denial) or "none (the whole log is scored with GPS)"
    lines = [
        f"# {Path(str(metrics['log'])).name}: {r.status}", "",
        f"Replay of an imported {metrics['kind']} log ({metrics['duration_s']:.1f} s) with the `{metrics['estimator']}` "
        f"estimator, IMU noise `{metrics['imu_noise']}`, scored against {metrics['reference']}.",
        *([f"Ended: {r.reason}"] if r.reason else []), "",
        f"GPS denied: {windows}. Scored over {metrics['scored_over']} ({metrics['n_epochs']} GPS epochs).", "",
        "| figure | value |", "| --- | --- |",
        f"| horizontal RMSE (m) | {_fmt(metrics['rmse_h_m'])} |",
        f"| 3-D RMSE (m) | {_fmt(metrics['rmse_3d_m'])} |",
        f"| max horizontal error (m) | {_fmt(metrics['max_err_h_m'])} |",
        f"| final horizontal error (m) | {_fmt(metrics['final_err_h_m'])} |",
        f"| drift rate in the first window (m/s) | {_fmt(metrics['drift_rate_mps'])} |",
        f"| NEES, 3-D (against the GPS) | {_fmt(metrics['nees_pos_mean'])} |",
        f"| × real time | {_fmt(metrics['realtime_factor'], '×')} |", "",
        "![horizontal error](error.png)" if len(r.t) else "", "",
        "Files: `metrics.json`, `error.png`, `estimate.tum`, `truth.tum` "
        f"(`{metrics['tum']['rmse_h_m']}` gives the horizontal RMSE)", ""]
    return "\n".join(lines)
