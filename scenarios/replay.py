"""Re-run the estimator on a recorded flight (`orthonav replay`).

Layering: `logs/` only reads and writes recordings (it imports nav and nothing above it);
the replay *driver* lives here because it rebuilds the run's components from the scenario
stored in the recording (`scenarios.world`), optionally re-runs a matcher
(`scenarios.fix_source`), and scores with the live run's own code (`scenarios.report`).

What is fed, in the order it was written (`Flight.timeline`, the order the live loop pushed
it): IMU, GPS, baro and heading to the estimator and to the dead-reckoning twin, the recorded
absolute fixes to the estimator at their arrival, and at every recorded truth sample the
estimates are sampled for scoring, exactly as the live loop does. It also asks the estimator
for its state at the other instants the live loop did (each autopilot update once it flew on
the estimate, each camera trigger's prior): the estimator caches its IMU-rate head
prediction, whose covariance depends in the last bits on when it was asked. With unchanged code and
settings the metrics therefore repeat the live run's bit for bit (wall-clock figures aside).

`rematch=True` ignores the recorded fixes and frame rejections and re-localizes every
recorded camera frame with the scenario's fix source (or a `--set matcher.*` variant) around
the replayed estimate, through the fault injector and the latency queue, as live. It needs
the frames in the recording (`record.camera_every_n = 1`, png for identical pixels).

A truncated recording replays its readable prefix with status "truncated" (exit code 3).

A fix is scored against the camera centre at its capture time, computed from the recorded
truth sample of that time (interpolated when the record rate is not a multiple of the camera
rate: then the fix figures are close to, not equal to, the live run's).

Limits: the truth and the flown trajectory are the recorded ones (the autopilot does not
fly on the replayed estimate), so overrides change the scoring of the estimate, not the
path; a run that ended early keeps its recorded status unless the replayed estimator fails.
Which injected fault a recorded *fix* carried is not in the recording (frame rejections keep
theirs), so `faults_injected` counts only rejected frames in a plain replay.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from orthonav.logs.reader import Flight, read_flight
from orthonav.logs.schemas import from_record
from orthonav.nav.camera import camera_pose
from orthonav.nav.errors import ConfigError, LogError
from orthonav.nav.messages import AbsoluteFix, BaroSample, CameraFrame, GpsFix, HeadingSample, ImuSample, TruthState
from orthonav.scenarios.fix_source import localize_trigger
from orthonav.scenarios.loader import parse_override, scenario_from_dict
from orthonav.scenarios.log_replay import is_imported
from orthonav.scenarios.runner import (
    STAGES,
    FixRecord,
    FrameRecord,
    HeadingTrack,
    RunResult,
    Track,
    refused_outcome,
    restart_counts,
    settle_fixes,
)
from orthonav.scenarios.schema import Scenario
from orthonav.scenarios.world import build_world

# --set keys a replay may change: what the estimator is and how it is tuned, and (with
# --rematch) the matcher. Anything else would describe a different flight than the recorded one.
REPLAY_SECTIONS = ("estimator",)
REMATCH_SECTIONS = ("estimator", "matcher", "fix_source", "faults", "relocalization")
_MEASUREMENTS = (ImuSample, GpsFix, BaroSample, HeadingSample)

Progress = Callable[[float, float], None]


def load_recording(path: str | Path, *, imported_ok: bool = False) -> Flight:
    """Read a recording for replay; a truncated one yields its readable prefix with a
    `TruncatedLogWarning` (a missing, empty or non-orthonav file raises LogError). A log
    written by `orthonav import-log` is returned as it is with `imported_ok` (it replays
    through scenarios.log_replay), else refused."""
    flight = read_flight(path, recover=True)
    if is_imported(flight):
        if imported_ok:
            return flight
        raise LogError(f"{flight.path}: an imported autopilot log, not a recorded run: `orthonav replay` replays it, "
                       "but this needs a run recorded by `orthonav run` (its scenario and truth)")
    if "scenario" not in flight.run:
        raise LogError(f"{flight.path}: the recording holds no scenario (metadata 'run'.scenario); "
                       "only runs recorded by `orthonav run` and logs imported by `orthonav import-log` can be replayed")
    if not flight.truth:
        raise LogError(f"{flight.path}: the recording holds no truth samples to score a replay against")
    return flight


class RecordingWarning(UserWarning):
    """A recording lacks a channel its scenario had: the replay runs without it."""


def check_channels(flight: Flight, scenario: Scenario, rematch: bool = False) -> list[str]:
    """What the replay will lack: raises LogError without IMU samples (nothing to propagate),
    returns a line per optional channel the recorded scenario had and the recording does not
    (GPS, baro, heading, the fixes: the replay then runs without them, so its figures are not
    the recorded run's)."""
    if not flight.imu:
        raise LogError(f"{flight.path}: the recording holds no IMU samples (/nav/imu): nothing to replay the estimator on")
    missing = []
    sensors = scenario.sensors
    for name, topic, present, expected in (
            ("GPS", "/nav/gps", flight.gps, True),
            ("baro", "/nav/baro", flight.baro, sensors.baro.enabled),
            ("heading", "/nav/heading", flight.heading, sensors.heading.enabled),
            ("absolute fixes", "/nav/absolute_fix",
             flight.fixes or [r for r in flight.rejections if r.reason.startswith("fix:")], not rematch)):
        if expected and not present:
            missing.append(f"{flight.path}: no {name} ({topic}) though the recorded scenario had them: "
                           "the replay runs without")
    return missing


def replay_scenario(flight: Flight, overrides: Sequence[str] = (), *, rematch: bool = False) -> Scenario:
    """The scenario as recorded with `overrides` (estimator keys; matcher/fix keys with
    rematch) applied; other keys raise ConfigError."""
    allowed = REMATCH_SECTIONS if rematch else REPLAY_SECTIONS
    for text in overrides:
        path, _ = parse_override(text)
        if path[0] not in allowed:
            raise ConfigError(f"--set {text!r}: a replay can only change {', '.join(k + '.*' for k in allowed)} "
                              f"(the rest is the recorded flight{'' if rematch else '; matcher keys need --rematch'})")
    return scenario_from_dict(flight.run["scenario"], source=f"{flight.path} (recorded scenario)",
                              overrides=list(overrides))


def replay(path: str | Path | Flight, overrides: Sequence[str] = (), *, rematch: bool = False,
           progress: Progress | None = None, sample_hook: Callable | None = None) -> RunResult:
    """Replay a recording (a path, or a Flight already read) and return the RunResult a
    live run would have (see the module docstring). `sample_hook(truth, estimate)` is
    called at every truth sample (the MAVLink streamer uses it)."""
    flight = path if isinstance(path, Flight) else load_recording(path)
    scenario = replay_scenario(flight, overrides, rematch=rematch)
    missing = check_channels(flight, scenario, rematch)
    for line in missing:
        warnings.warn(line, RecordingWarning, stacklevel=2)
    t0 = time.perf_counter()
    world = build_world(scenario)
    result = _Replay(flight, world, rematch, progress, sample_hook).execute(time.perf_counter() - t0)
    result.warnings = missing
    return result


class _Replay:
    def __init__(self, flight: Flight, world, rematch: bool, progress: Progress | None,
                 sample_hook: Callable | None) -> None:
        self.flight, self.world, self.s = flight, world, world.scenario
        self.rematch, self.progress, self.hook = rematch, progress, sample_hook
        sim = world.flight()  # not flown: its start state, step and autopilot rate
        truth0 = sim.truth  # a prior draws from the truth at t = 0, as live
        # Live, the autopilot asks the estimator for the state every `steps_per_update` physics
        # steps once it flies on the estimate, and every camera trigger asks for a prior; the
        # estimator's head prediction is cached, so its covariance depends (in the last bits) on
        # when it was asked. The replay asks at the same instants to repeat the run exactly.
        self.autopilot_every = sim.steps_per_update
        self.imu_per_step = bool(abs(world.imu.rate_hz * sim.aircraft.dt - 1.0) < 1e-9)
        denied = [e.t for e in flight.events if e.kind == "gps_denied"]
        self.on_estimate_from = denied[0] if denied else math.inf
        self.camera_times = sorted({f.t for f in flight.fixes} | {r.t for r in flight.rejections
                                                                   if r.reason.startswith("fix:")})
        self._n_imu = 0
        self.dt = sim.aircraft.dt
        self._sim_t = sim.truth.t
        self._last_imu_t = 0.0
        config = world.estimator_config(truth0)
        self.est, self.dr = world.estimator(config), world.estimator(config)
        self.truth_at = {tr.t: tr for tr in flight.truth}
        self._centres: np.ndarray | None = None
        self.fixes: list[FixRecord] = []
        self.frames: list[FrameRecord] = []
        self.counts: dict[str, int] = {}
        self.timers = dict.fromkeys(STAGES, 0.0)  # a replay spends its time in the estimators (and matcher)
        self.main_track, self.dr_track = Track(), Track()
        self.heading_track = HeadingTrack()
        self.times: list[float] = []
        self.truth: list[np.ndarray] = []
        self.truth_attitude: list[np.ndarray] = []
        self.queue: list[tuple[float, int, AbsoluteFix, int]] = []
        self._seq = itertools.count()
        self._step_t = -math.inf
        self.fix_source = world.fix_source() if rematch else None
        self.faults = world.faults() if rematch else None
        self.reloc = world.relocalization() if rematch else None
        # Camera triggers the live run recorded as relocalization attempts (a plain replay flags them).
        self.reloc_times = {e.t for e in flight.events if e.kind == "relocalization"}
        if rematch and (not flight.camera or self.s.record.camera_every_n != 1):
            raise LogError(f"{flight.path}: --rematch needs every camera frame, and the recording has "
                           f"{len(flight.camera)} (recorded with record.camera_every_n = {self.s.record.camera_every_n}; "
                           "record with record.camera_every_n = 1)")

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    def execute(self, setup_s: float) -> RunResult:
        start = time.perf_counter()
        end = _run_end(self.flight)
        duration = self.s.duration_s
        next_progress = 1.0
        for msg in self.flight.timeline:
            if isinstance(msg, _MEASUREMENTS):
                self._measurement(msg)
            elif isinstance(msg, AbsoluteFix):
                self._sensors_done()
                if not self.rematch:
                    self._fix_record(msg)
                    self._deliver(msg, len(self.fixes) - 1)
            elif isinstance(msg, TruthState):
                self._sample(msg)
                if self.progress is not None and msg.t >= next_progress:
                    self.progress(msg.t, duration)
                    next_progress = math.floor(msg.t) + 1.0
            elif isinstance(msg, CameraFrame) and self.rematch:
                self._camera(msg)
        if not self.rematch:
            self._frames_from_records()
        self.frames.sort(key=lambda f: f.t)
        t_end = end.get("t", self.flight.truth[-1].t)
        self.counts["fixes_accepted"] = settle_fixes(self.fixes, self.est, t_end)
        status, reason = end.get("status", "error"), end.get("reason", "the recording has no run_end event")
        if self.flight.truncated:
            status, reason = "truncated", f"the recording ends early: {self.flight.problem}"
        if self.est.failed is not None and status != "solver_failed":
            status, reason = "solver_failed", " ".join(self.est.failed.split())
        main_pos, main_cov = self.main_track.arrays()
        dr_pos, dr_cov = self.dr_track.arrays()
        return RunResult(
            scenario=self.s, status=status, reason=reason, traceback="", t_end=t_end,
            wall_s=time.perf_counter() - start, setup_s=setup_s, denial=self.world.denial,
            on_estimate_from=None if math.isinf(self.on_estimate_from) else self.on_estimate_from, t=np.array(self.times),
            truth=np.array(self.truth).reshape(-1, 3), estimate=main_pos, estimate_cov=main_cov,
            estimate_status=self.main_track.status, dead_reckoning=dr_pos, dead_reckoning_cov=dr_cov,
            fixes=self.fixes, frames=self.frames, stage_seconds=self.timers, counts=self.counts,
            estimator_log=self.est.log.summary(), dead_reckoning_log=self.dr.log.summary(), world=self.world,
            heading=self.heading_track.arrays(), heading_widenings=restart_counts(self.est),
            truth_attitude=np.array(self.truth_attitude).reshape(-1, 4), estimate_attitude=self.main_track.attitudes(),
        )

    # -- what the live loop does per message -------------------------------------------------------
    def _measurement(self, msg) -> None:
        self._step_to(msg.t)
        if isinstance(msg, ImuSample):
            if (self.imu_per_step and self._n_imu % self.autopilot_every == 0
                    and self._sim_t >= self.on_estimate_from - 1e-12):
                self.est.estimate(self._sim_t)  # the autopilot's call before this step
            self._n_imu += 1
            self._last_imu_t = msg.t
            self._sim_t += self.dt  # JSBSim's own clock: a running sum of its step
        a = time.perf_counter()
        self.est.push(msg)
        b = time.perf_counter()
        self.dr.push(msg)
        self.timers["estimator"] += b - a
        self.timers["dead_reckoning"] += time.perf_counter() - b
        self._count(type(msg).__name__)

    def _step_to(self, t: float) -> None:
        """A message of a later physics step: the previous step's due fixes go in first."""
        if t > self._step_t + 1e-9:
            self._sensors_done()
            self._deliver_due(self._step_t)
            self._step_t = t

    def _sensors_done(self) -> None:
        """After a step's sensors, live asks for the prior at a camera trigger."""
        if self.rematch:
            return
        while self.camera_times and self.camera_times[0] <= self._step_t + 1e-9:
            t = self.camera_times.pop(0)
            self.est.estimate(t)

    def _deliver_due(self, t: float) -> None:
        """With rematch: fixes whose arrival time has come by the end of the step at `t`
        (live, they go in after that step's measurements)."""
        while self.queue and self.queue[0][0] <= t + 1e-9:
            _, _, fix, index = heapq.heappop(self.queue)
            self._deliver(fix, index)

    def _deliver(self, fix: AbsoluteFix, index: int) -> None:
        if not self.est.push(fix):
            self.fixes[index].outcome = refused_outcome(self.est)
        self._count("fixes_delivered")

    def _truth_centre(self, t: float) -> np.ndarray:
        """The camera centre at capture time `t`, what live scores a fix against. Exact when a
        truth sample has that time (record.rate_hz a multiple of camera.rate_hz, the usual
        case); otherwise interpolated linearly between the recorded samples' centres."""
        tr = self.truth_at.get(t)
        if tr is not None:
            return camera_pose(self.world.camera, tr.position_ned, tr.attitude).position_ned
        if self._centres is None:
            self._centres = np.array([camera_pose(self.world.camera, x.position_ned, x.attitude).position_ned
                                      for x in self.flight.truth])
        times = [x.t for x in self.flight.truth]
        return np.array([np.interp(t, times, self._centres[:, i]) for i in range(3)])

    def _fix_record(self, fix: AbsoluteFix, fault: str = "", relocalization: bool | None = None) -> None:
        reloc = fix.t in self.reloc_times if relocalization is None else relocalization
        self.fixes.append(FixRecord(fix.t, fix.t_arrival, fix.position_ned, fix.cov_position,
                                    self._truth_centre(fix.t), fault, relocalization=reloc))

    def _frames_from_records(self) -> None:
        where = f"{self.flight.path}: run_end event's pending_fixes"
        pending = [from_record(AbsoluteFix, dict(rec), where) for rec in _run_end(self.flight).get("pending_fixes", [])]
        for fix in pending:  # made live, never delivered before the run ended
            self._fix_record(fix)
        for fix in [*self.flight.fixes, *pending]:
            self.frames.append(FrameRecord(fix.t, "", "", fix.n_matches, fix.n_inliers, "", 0.0, fix.t in self.reloc_times))
            self._count("frames")
        for r in self.flight.rejections:
            if r.reason.startswith("fix:"):
                d = r.detail
                self.frames.append(FrameRecord(r.t, r.reason[4:], d.get("detail", ""), d.get("n_matches", 0),
                                               d.get("n_inliers", 0), d.get("fault", ""), 0.0, r.t in self.reloc_times))
                self._count("frames")

    def _camera(self, frame: CameraFrame) -> None:
        t = frame.t
        self._step_to(t)
        truth = self.truth_at.get(t)
        if truth is None:
            raise LogError(f"{self.flight.path}: no truth sample at camera frame t={t!r} (needed to score fixes)")
        step = localize_trigger(self.est, self.fix_source, self.reloc, self.faults, t, frame, truth)
        attempt, reloc = step.attempt, step.event is not None
        spent = step.estimate_s + step.localize_s
        self.timers["matcher"] += spent
        self._count("frames")
        self.frames.append(FrameRecord.of(t, attempt, spent, reloc))
        if attempt.fix is not None:
            self._fix_record(attempt.fix, attempt.fault, reloc)
            heapq.heappush(self.queue, (attempt.fix.t_arrival, next(self._seq), attempt.fix, len(self.fixes) - 1))

    def _sample(self, truth: TruthState) -> None:
        self._step_to(truth.t)
        self._sensors_done()
        self._deliver_due(truth.t)
        est, dr = self.est.estimate(truth.t), self.dr.estimate(truth.t)
        self.times.append(truth.t)
        self.truth.append(truth.position_ned)
        self.truth_attitude.append(truth.attitude)
        self.main_track.add(est, self.est.initialized)
        self.heading_track.add(est, self.est, truth, self.world.compass_bias_at(truth.t))
        self.dr_track.add(dr, self.dr.initialized)
        if self.hook is not None and self.est.initialized:
            self.hook(truth, est)


def _run_end(flight: Flight) -> dict:
    for e in reversed(flight.events):
        if e.kind == "run_end":
            return {**e.detail, "t": e.t}
    return {}
