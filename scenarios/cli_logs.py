"""`orthonav replay` and `orthonav mavlink`: work on recorded flights (registered in scenarios.cli).

Exit codes as `orthonav run`: 0 completed, 3 ended early (as recorded), 1 unexpected error,
2 bad input (a missing, corrupt or foreign file, a bad --set); a truncated recording replays
its readable prefix with a warning.
"""

from __future__ import annotations

import itertools
import time
import warnings
from pathlib import Path

import typer

from orthonav.nav.errors import ConfigError, OrthonavError
from orthonav.scenarios.cli_common import (
    EXIT_ENDED_EARLY,
    exit_code,
    fail,
    print_summary,
    second_interrupt_aborts,
    terminate_as_interrupt,
)
from orthonav.scenarios.log_replay import is_imported


def _load(flight: Path, imported_ok: bool = False):
    """Read a recording for replay; a truncated one warns on stderr and yields its prefix."""
    from orthonav.logs.reader import TruncatedLogWarning
    from orthonav.scenarios.replay import load_recording

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedLogWarning)
        try:
            f = load_recording(flight, imported_ok=imported_ok)
        except OrthonavError as exc:
            fail(exc)
    for w in caught:
        if issubclass(w.category, TruncatedLogWarning):
            typer.secho(f"warning: {w.message}; replaying its readable prefix", fg=typer.colors.YELLOW, err=True)
    return f


def parse_sweep(specs: list[str]) -> list[tuple[str, tuple[str, ...]]]:
    """`key=v1,v2` (repeatable) -> the grid's configurations as (label, overrides); values are
    TOML text as for --set (a value holding a comma needs its own --sweep per setting)."""
    axes = []
    for spec in specs:
        if "=" not in spec:
            raise ConfigError(f"--sweep {spec!r}: expected key.path=v1,v2,...")
        key, raw = (part.strip() for part in spec.split("=", 1))
        values = [v.strip() for v in raw.split(",") if v.strip()]
        if not key or not values:
            raise ConfigError(f"--sweep {spec!r}: expected key.path=v1,v2,... with at least one value")
        axes.append([f"{key}={v}" for v in values])
    return [(",".join(combo), combo) for combo in itertools.product(*axes)]


def replay(
    flight: Path = typer.Argument(..., help="a flight.mcap recorded by `orthonav run`"),
    out: Path = typer.Option(..., "--out", help="output folder (metrics.json, report.md, plots)"),
    estimator: str = typer.Option(None, "--estimator", help="replay with this estimator (gtsam, ekf)"),
    set_: list[str] = typer.Option([], "--set", help="override an estimator value: estimator.key=value (repeatable)"),
    rematch: bool = typer.Option(False, "--rematch", help="re-run the fix source on the recorded camera frames"),
    sweep: list[str] = typer.Option([], "--sweep", help="replay once per value: key=v1,v2,... (repeatable: a grid); "
                                                        "writes results.csv/parquet and summary.md"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace another run's outputs in --out"),
) -> None:
    """Re-run the estimator on a recorded flight; same metrics.json/report as a live run.

    With unchanged code and settings the metrics repeat the recorded run's exactly."""
    from orthonav.scenarios.outputs import prepare_output_folder
    from orthonav.scenarios.replay import RecordingWarning
    from orthonav.scenarios.replay import replay as run_replay
    from orthonav.scenarios.report import write_outputs

    f = _load(flight, imported_ok=True)
    try:
        prepare_output_folder(out, overwrite)  # before the work: a bad --out is not found at the end
    except OrthonavError as exc:
        fail(exc)
    overrides = [*(["estimator.name=" + estimator] if estimator else []), *set_]
    if is_imported(f):
        _replay_imported(f, out, overrides, rematch, sweep)
    try:
        configs = parse_sweep(sweep) if sweep else [("", ())]
        if sweep:
            from orthonav.scenarios.replay import replay_scenario
            from orthonav.scenarios.sweep import slug

            for _, extra in configs:  # every setting checked before the first replay
                replay_scenario(f, [*overrides, *extra], rematch=rematch)
        results = []
        for label, extra in configs:
            target = out / "runs" / slug(label) if sweep else out
            with warnings.catch_warnings():  # said once below, as a line of its own
                warnings.simplefilter("ignore", RecordingWarning)
                result = run_replay(f, [*overrides, *extra], rematch=rematch)
            for line in result.warnings:
                typer.secho(f"warning: {line}", fg=typer.colors.YELLOW, err=True)
            results.append((label, write_outputs(result, target)))
    except OrthonavError as exc:
        fail(exc)
    if not sweep:
        print_summary(results[0][1], out)
        raise typer.Exit(code=exit_code(results[0][1]))
    summary = _write_sweep(f, overrides, results, out)
    for label, m in results:
        typer.echo(f"{label}: {m['status']}, horizontal RMSE {m['rmse_h_m']}")
    typer.echo(f"summary: {summary}")
    raise typer.Exit(code=0 if all(m["status"] == "completed" for _, m in results) else EXIT_ENDED_EARLY)


def parse_window(text: str) -> list[float]:
    """`START:END` in seconds from the log's first sample (`START:` or `START:end`: to the end)."""
    start, sep, end = text.partition(":")
    try:
        if not sep:
            raise ValueError
        window = [float(start), float("inf") if end.strip() in ("", "end") else float(end)]
    except ValueError:
        raise ConfigError(f"--gps-denied {text!r}: expected START:END in seconds (START: or START:end for the rest of "
                          "the log)") from None
    return window


def import_log(
    log: Path = typer.Argument(..., help="an autopilot log: ArduPilot .tlog or .bin (DataFlash), PX4 .ulg"),
    out: Path = typer.Option(..., "--out", help="output folder: flight.mcap (replay it with `orthonav replay`)"),
    gps_denied: list[str] = typer.Option([], "--gps-denied", help="START:END (s from the log start) without GPS in "
                                                                  "the replay (repeatable; START: = to the end)"),
    imu: str = typer.Option(None, "--imu", help="IMU noise preset the replay's estimator assumes (default: "
                                                "consumer-mems; --set imu.* at replay)"),
    imu_instance: int = typer.Option(0, "--imu-instance", help="which IMU of the log (0, 1, 2)"),
    recover: bool = typer.Option(False, "--recover", help="keep the readable prefix of a truncated log"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace another import's or run's outputs in --out"),
) -> None:
    """Import an autopilot log as a replayable recording (every GPS fix kept; the windows apply at replay)."""
    from orthonav.scenarios.log_replay import import_for_replay
    from orthonav.scenarios.outputs import prepare_output_folder

    try:
        windows = [parse_window(w) for w in gps_denied]
        prepare_output_folder(out, overwrite)
        imported = import_for_replay(log, out / "flight.mcap", windows, imu_preset=imu, imu_instance=imu_instance,
                                     recover=recover)
    except OrthonavError as exc:
        fail(exc)
    st = imported.stats
    typer.echo(f"{log}: {imported.kind}, {st['imported']['imu']} IMU ({st.get('imu_rate_hz', 0):.0f} Hz), "
               f"{st['imported']['gps']} GPS, {st['imported']['baro']} baro, {st['imported']['heading']} heading")
    for key, note in imported.notes.items():
        typer.echo(f"  {key}: {note}")
    if imported.truncated:
        typer.secho(f"warning: {imported.problem}; its readable prefix was imported", fg=typer.colors.YELLOW, err=True)
    typer.echo(f"wrote {out / 'flight.mcap'}; replay: orthonav replay {out / 'flight.mcap'} --out {out / 'replay'}")


def _replay_imported(flight, out: Path, overrides: list[str], rematch: bool, sweep: list[str]) -> None:
    """`replay` of a log written by `import-log`: the estimator on the autopilot's sensors, scored
    against the log's GPS inside the denied windows (scenarios.log_replay)."""
    from orthonav.scenarios.log_replay import replay_log, replay_settings, write_log_outputs

    if rematch or sweep:
        fail(ConfigError(f"{flight.path}: an imported log has no camera frames to re-match and is replayed once per "
                         "call: --rematch and --sweep are for recorded runs"))
    try:
        settings = replay_settings(flight, overrides)
        with terminate_as_interrupt():
            result = replay_log(flight, settings)
        with second_interrupt_aborts():
            metrics = write_log_outputs(result, out)
    except OrthonavError as exc:
        fail(exc)
    windows = ", ".join(f"{a:g}-{b:g} s" for a, b in result.denial) or "none"
    typer.echo(f"{metrics['status']}: {metrics['kind']} log, {metrics['duration_s']:.1f} s, GPS denied {windows}; "
               f"horizontal RMSE {metrics['rmse_h_m'] if metrics['rmse_h_m'] is None else round(metrics['rmse_h_m'], 3)} m "
               f"over {metrics['n_epochs']} GPS epochs -> {out / 'report.md'}")
    raise typer.Exit(code=exit_code(metrics))


def _write_sweep(flight, overrides: list[str], results: list[tuple[str, dict]], out: Path) -> Path:
    """One row per setting through the sweep's own results writer (CSV, Parquet, summary.md)."""
    from orthonav.scenarios.sweep import Sweep, flatten_metrics, write_results

    sc = flight.run["scenario"]
    rows = [{"config": label, "seed": m["seed"], "status": m["status"],
             "error": m["reason"] if m["status"] != "completed" else "", **flatten_metrics(m)} for label, m in results]
    sweep = Sweep(name=f"replay of {flight.path.name}", description=f"Replays of `{flight.path}` (scenario "
                  f"{sc.get('name')!r}); the flight and its measurements are the same in every row.",
                  scenario=str(flight.path), seeds=[int(sc.get("seed", 0))], common=list(overrides), grid={},
                  source=flight.path)
    return write_results(sweep, rows, out, "in-process replays")


def mavlink(
    out: str = typer.Option("udpout:127.0.0.1:14550", "--out", help="MAVLink URL (udpout:, udpin:, tcp:); loopback "
                                                                     "unless --allow-remote"),
    replay_file: Path = typer.Option(None, "--replay", help="stream the estimate of a replay of this flight.mcap"),
    scenario: str = typer.Option(None, "--scenario", help="stream the estimate of a live run of this scenario"),
    rate_hz: float = typer.Option(10.0, "--rate-hz", help="GPS_INPUT/ODOMETRY rate in estimate time"),
    speed: float = typer.Option(1.0, "--speed", help="estimate time per wall second (0: as fast as possible)"),
    set_: list[str] = typer.Option([], "--set", help="override (estimator.* for a replay; any key for a scenario)"),
    run_out: Path = typer.Option(None, "--run-out", help="with --scenario: folder for the run's outputs"),
    allow_remote: bool = typer.Option(False, "--allow-remote", help="allow a non-loopback address"),
    autopilot: str = typer.Option("generic", "--autopilot", help="ardupilot (GPS_INPUT; ODOMETRY as LOCAL_FRD), px4 "
                                                                 "(ODOMETRY, LOCAL_NED) or generic (both)"),
    messages: str = typer.Option(None, "--messages", help="which to send (comma-separated; default: the autopilot's)"),
    sysid: int = typer.Option(1, "--sysid", help="MAVLink system id (the vehicle's, for a companion computer)"),
    compid: int = typer.Option(197, "--compid", help="MAVLink component id (197: visual-inertial odometry)"),
    gps_start: str = typer.Option(None, "--gps-start", help="UTC of estimate time 0 (ISO 8601) for GPS_INPUT's "
                                                            "week and ms (default: now; ArduPilot needs week > 0)"),
    yaw: bool = typer.Option(True, "--yaw/--no-yaw", help="GPS_INPUT carries our heading (ArduPilot then may use it "
                                                         "as its yaw source; --no-yaw leaves it to the compass)"),
    geoid: float = typer.Option(None, "--geoid-undulation-m", help="geoid height above the ellipsoid subtracted for "
                                                                   "GPS_INPUT's MSL alt (default: EGM2008 at each fix)"),
) -> None:
    """Stream the estimate of a replay or a run as MAVLink GPS_INPUT and ODOMETRY.

    GPS_INPUT is ArduPilot's external-GPS path, ODOMETRY PX4's external-vision path; the
    stream is paced to the wall clock by --speed."""
    from orthonav.logs.mavlink_bridge import PEER_TIMEOUT_S, MavlinkBridge, gps_seconds

    if (replay_file is None) == (scenario is None):
        fail(ConfigError("mavlink: give exactly one of --replay FLIGHT.mcap or --scenario SCENARIO"))
    if speed < 0:
        fail(ConfigError(f"--speed: expected >= 0 (0: no pacing), got {speed}"))
    try:
        gps_t0 = gps_seconds(gps_start)
    except ConfigError as exc:
        fail(exc)
    try:
        if replay_file is not None:
            flight = _load(replay_file)
            frame, source = flight.frame, lambda hook: _replay_with(flight, set_, hook)
        else:
            from orthonav.scenarios.loader import load_scenario
            from orthonav.scenarios.world import build_world

            sc = load_scenario(scenario, set_)
            world = build_world(sc)
            frame, source = world.nav_map.frame, lambda hook: _run_with(sc, world, run_out, hook)
        if replay_file is not None and len(flight.estimates) > 1:
            recorded_hz = (len(flight.estimates) - 1) / max(flight.estimates[-1].t - flight.estimates[0].t, 1e-9)
            if rate_hz > 1.05 * recorded_hz:
                typer.secho(f"warning: --rate-hz {rate_hz:g} exceeds the recording's estimate rate ({recorded_hz:.3g} Hz): "
                            "at most that many are sent", fg=typer.colors.YELLOW, err=True)
        names = tuple(n.strip() for n in messages.split(",") if n.strip()) if messages is not None else None
        if out.startswith("udpin:"):
            typer.echo(f"listening on {out}: waiting up to {PEER_TIMEOUT_S:g} s for the autopilot or GCS to send first",
                       err=True)
        with MavlinkBridge(frame, out, rate_hz, allow_remote=allow_remote, messages=names, autopilot=autopilot,
                           source_system=sysid,
                           source_component=compid, geoid_undulation_m=geoid, gps_time_at_t0_s=gps_t0,
                           send_yaw=yaw) as bridge:
            bridge.send_origin()
            pace = _Pacer(speed)

            def hook(truth, est) -> None:
                if bridge.send(est):
                    pace.wait(est.t)

            result = source(hook)
    except OrthonavError as exc:
        fail(exc)
    typer.echo(f"{result.status}: sent {bridge.sent['GPS_INPUT']} GPS_INPUT, {bridge.sent['ODOMETRY']} ODOMETRY, "
               f"{bridge.sent['HEARTBEAT']} HEARTBEAT to {bridge.url} over {result.t_end:.1f} s")
    typer.echo(f"  for {bridge.autopilot.name}: {bridge.autopilot.setup}; MSL heights from {bridge.geoid}")


def _replay_with(flight, overrides, hook):
    from orthonav.scenarios.replay import replay as run_replay

    return run_replay(flight, overrides, sample_hook=hook)


def _run_with(sc, world, out, hook):
    from orthonav.scenarios.runner import run

    return run(sc, out, world=world, on_sample=hook)


class _Pacer:
    """Sleeps so that estimate time advances `speed` times as fast as the wall clock."""

    def __init__(self, speed: float) -> None:
        self.speed, self.start, self.t0 = speed, None, 0.0

    def wait(self, t: float) -> None:
        if self.speed == 0:
            return
        now = time.monotonic()
        if self.start is None:
            self.start, self.t0 = now, t
            return
        delay = self.start + (t - self.t0) / self.speed - now
        if delay > 0:
            time.sleep(delay)
