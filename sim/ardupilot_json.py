"""Our JSBSim aircraft as the physics of a real ArduPilot SITL, through ArduPilot's JSON backend.

ArduPilot started with ``--model JSON:127.0.0.1`` does not simulate its vehicle: every physics
frame it sends its servo outputs by UDP to a physics process and waits for the state that
results. Our side of that protocol (written from ArduPilot's description of it in
``libraries/SITL/examples/JSON/readme.md`` and from the behaviour of its SITL; no ArduPilot code
is used here):

* ArduPilot -> physics, UDP to port ``9002 + 10 * I`` (I the SITL instance, ``-I``), one binary
  little-endian frame per physics step: uint16 magic 18458, uint16 frame_rate (Hz, the step it
  asks for), uint32 frame_count, uint16 pwm[16] (µs) -- 40 bytes; with ``SERVO_32_ENABLE 1``
  magic 29569 and pwm[32] -- 72 bytes.
* physics -> ArduPilot, to the address and port the frame came from: one JSON object, preceded
  and followed by a newline (ArduPilot takes the text between the last two newlines it holds):
  ``timestamp`` (s, absolute physics time), ``imu.gyro`` (rad/s body), ``imu.accel_body``
  (m/s², specific force, body), ``position`` (NED m from ArduPilot's home, i.e. ``--home``),
  ``velocity`` (NED m/s), and ``quaternion`` (w, x, y, z, body->NED) -- which is exactly our
  body FRD / NED convention -- plus the optional ``airspeed`` (m/s). ArduPilot's parser is
  string matching (``"key":[a,b,c]``), so the JSON is written without spaces.
* ArduPilot advances its own clock by the difference of successive timestamps and adapts the
  frame rate it asks for to the step it is given; it sends the next frame (frame_count + 1) when
  our reply was parsed, and re-sends the same frame (same frame_count) after about 1 s without a
  reply. So we step the physics once per *new* frame, answer a repeated frame again without
  stepping, and treat a frame_count that goes back as a restarted SITL (an error here).

Time: each new frame advances the aircraft by ``max(1, round(1 / (frame_rate * dt)))`` JSBSim
steps, so a frame rate above ``1/dt`` is served at the aircraft's own step (ArduPilot then
follows that step: ArduPlane 4.7.0-dev asked for 1200 Hz, then 201 Hz once served at 5 ms). Everything here is a function of the servo stream alone (no wall clock in
the physics), so the same frames give the same replies.

Controls: `plane_controls` maps ArduPlane's default outputs (SERVO1 aileron, SERVO2 elevator,
SERVO3 throttle, SERVO4 rudder) to JSBSim's normalised commands with no sign change -- the same
mapping ArduPilot's own JSBSim backend (``--model jsbsim``) writes to ``fcs/*-cmd-norm``. That
backend's parameter file, ``plane-jsbsim.parm``, sets ``SERVO2_REVERSED 1`` and ``SERVO4_REVERSED 1``
(and ``RC2_REVERSED 1``, ``RC4_REVERSED 1``; aileron not reversed; ``SERVO3_MIN 1000``,
``SERVO3_MAX 2000``): ArduPlane's nose-up elevator and right-yaw rudder demands then come out
below 1500 µs, which JSBSim reads as negative elevator (nose up) and negative rudder (yaw right).
Start ArduPlane with ``plane-jsbsim.parm`` (or those four reversals) for these signs to hold.

`copter_controls` maps ArduCopter's motor outputs to a `MotorCommand` for a multirotor flown per
motor (``Aircraft("F450", ..., per_motor=True)``): SERVO1..4 are frame X's motors 1..4 (front
right, aft left, front left, aft right), the F450's JSBSim engines 0..3 in the same order, each
(pwm - 1000) / 1000 in [0, 1] (ArduCopter's default MOT_PWM_MIN/MAX 1000/2000 µs; 0 µs, no
output, reads as stopped). The F450's rotors 0 and 1 turn counter-clockwise seen from above and
2 and 3 clockwise, as frame X's motors 1, 2 and 3, 4, so ArduCopter's yaw mixing holds unchanged.
"""

from __future__ import annotations

import json
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from orthonav.nav.errors import ConfigError, SimError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.messages import TruthState
from orthonav.nav.rotation import quat_to_dcm
from orthonav.sim.aircraft import Aircraft, MotorCommand
from orthonav.sim.autopilot import ControlCommand

MAGIC_16 = 18458  # 16 servo channels
MAGIC_32 = 29569  # 32 servo channels (SERVO_32_ENABLE 1)
_HEADER = struct.Struct("<HHI")
_LENGTHS = {MAGIC_16: _HEADER.size + 2 * 16, MAGIC_32: _HEADER.size + 2 * 32}
BASE_PORT = 9002  # ArduPilot sends its servo frames to BASE_PORT + 10 * instance


def json_port(instance: int = 0) -> int:
    """The UDP port ArduPilot SITL instance `instance` (``-I``) sends its servo frames to."""
    if isinstance(instance, bool) or not isinstance(instance, int) or not 0 <= instance < 100:
        raise ConfigError(f"json_port.instance: expected a SITL instance 0..99, got {instance!r}")
    return BASE_PORT + 10 * instance


def sitl_home(frame: LocalFrame, heading_rad: float = 0.0) -> tuple[float, float, float, float]:
    """ArduPilot's ``--home lat,lon,alt,yaw`` (deg, deg, m, deg) for replies made in `frame`: the
    JSON ``position`` is NED from that home, so home must be `frame`'s origin. The altitude is
    the origin's height above the WGS84 ellipsoid, which ArduPilot takes as AMSL (no geoid)."""
    return (frame.lat0_deg, frame.lon0_deg, frame.h0_m, math.degrees(heading_rad) % 360.0)


# --------------------------------------------------------------------------- servo frames
@dataclass(frozen=True)
class ServoFrame:
    """One servo output frame of ArduPilot SITL: the physics step it asks for (`frame_rate`, Hz),
    its counter, and the PWM of each output channel in µs (index 0 is SERVO1)."""

    frame_rate: int
    frame_count: int
    pwm: tuple[int, ...]
    magic: int = MAGIC_16


def parse_servo_frame(data: bytes) -> ServoFrame:
    """Decode one UDP datagram from ArduPilot; SimError naming the magic or length if it is not a
    16- or 32-channel servo frame."""
    if len(data) < _HEADER.size:
        raise SimError(f"ardupilot_json: servo frame of {len(data)} bytes is shorter than its {_HEADER.size}-byte header")
    magic, frame_rate, frame_count = _HEADER.unpack_from(data)
    if magic not in _LENGTHS:
        raise SimError(f"ardupilot_json: servo frame magic {magic} is not {MAGIC_16} (16 channels) or {MAGIC_32} (32 channels)")
    if len(data) != _LENGTHS[magic]:
        raise SimError(f"ardupilot_json: servo frame with magic {magic} is {len(data)} bytes, expected {_LENGTHS[magic]}")
    n = (len(data) - _HEADER.size) // 2
    return ServoFrame(frame_rate, frame_count, struct.unpack_from(f"<{n}H", data, _HEADER.size), magic)


def pack_servo_frame(frame: ServoFrame) -> bytes:
    """The datagram ArduPilot would send for `frame` (for tests and replays)."""
    if frame.magic not in _LENGTHS or len(frame.pwm) != (_LENGTHS[frame.magic] - _HEADER.size) // 2:
        raise ConfigError(f"pack_servo_frame: magic {frame.magic} with {len(frame.pwm)} channels is not a JSON servo frame")
    return _HEADER.pack(frame.magic, frame.frame_rate, frame.frame_count) + struct.pack(f"<{len(frame.pwm)}H", *frame.pwm)


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def plane_controls(pwm: Sequence[int]) -> ControlCommand:
    """ArduPlane's default channels to JSBSim commands: SERVO1 aileron, SERVO2 elevator, SERVO4
    rudder as (pwm - 1500) / 500 in [-1, 1]; SERVO3 throttle as (pwm - 1000) / 1000 in [0, 1].
    No sign change: see the module docstring (plane-jsbsim.parm reverses SERVO2 and SERVO4).
    A channel at 0 µs (ArduPilot outputs nothing) reads as neutral, throttle as 0."""
    if len(pwm) < 4:
        raise SimError(f"plane_controls: expected at least 4 servo channels, got {len(pwm)}")

    def surface(us: int) -> float:
        return 0.0 if us == 0 else _clip((us - 1500) / 500.0, -1.0, 1.0)

    throttle = 0.0 if pwm[2] == 0 else _clip((pwm[2] - 1000) / 1000.0, 0.0, 1.0)
    return ControlCommand(aileron=surface(pwm[0]), elevator=surface(pwm[1]), rudder=surface(pwm[3]), throttle=throttle)


COPTER_MOTORS = 4  # frame X quad: SERVO1..4
# The physics step ArduCopter wants (s): its servo frames come at 1200 Hz, three per 400 Hz main
# loop, and it refuses to arm with a slower gyro ("Gyro 0 rate 200Hz < loop rate x1.8"), so a
# multirotor flown by ArduCopter steps at this dt (one JSBSim step per frame).
COPTER_DT = 1.0 / 1200.0


def copter_controls(pwm: Sequence[int]) -> MotorCommand:
    """ArduCopter's frame X motor outputs SERVO1..4 to per-motor commands (pwm - 1000) / 1000,
    clipped to [0, 1]; a channel at 0 µs (no output) reads as stopped. See the module docstring
    for the motor order and spin senses."""
    if len(pwm) < COPTER_MOTORS:
        raise SimError(f"copter_controls: expected at least {COPTER_MOTORS} servo channels, got {len(pwm)}")
    return MotorCommand(tuple(0.0 if us == 0 else _clip((us - 1000) / 1000.0, 0.0, 1.0) for us in pwm[:COPTER_MOTORS]))


# --------------------------------------------------------------------------- the reply
def physics_reply(truth: TruthState, t: float) -> bytes:
    """The JSON line ArduPilot reads for state `truth` at physics time `t` (s): NED position and
    velocity in `truth`'s frame (which must be ArduPilot's home), body FRD rate and specific
    force, the body->NED quaternion (w, x, y, z) and the true airspeed. SimError if any value
    is not finite (ArduPilot would take a NaN as a number)."""
    values = {
        "timestamp": float(t),
        "imu": {"gyro": [float(v) for v in truth.angular_rate], "accel_body": [float(v) for v in truth.specific_force]},
        "position": [float(v) for v in truth.position_ned],
        "velocity": [float(v) for v in truth.velocity_ned],
        "quaternion": [float(v) for v in truth.attitude],
        "airspeed": float(truth.airspeed_mps),
    }
    flat = [values["timestamp"], values["airspeed"], *values["imu"]["gyro"], *values["imu"]["accel_body"], *values["position"],
            *values["velocity"], *values["quaternion"]]
    if not all(math.isfinite(v) for v in flat):
        raise SimError(f"ardupilot_json: state at t={t:.3f} s is not finite: {values}")
    return b"\n" + json.dumps(values, separators=(",", ":")).encode("ascii") + b"\n"


def held_state(truth: TruthState, gravity_mps2: float = 9.80665) -> TruthState:
    """`truth` held still where it is, as on a launch rail or a crane: no velocity, no rotation,
    the accelerometers reading gravity alone (and no airspeed). What ArduPilot is sent while it
    boots, before the aircraft is released; a state it can hold without contradiction."""
    c_bn = quat_to_dcm(truth.attitude)  # body -> NED
    return replace(truth, velocity_ned=np.zeros(3), angular_rate=np.zeros(3),
                   specific_force=c_bn.T @ np.array([0.0, 0.0, -gravity_mps2]), airspeed_mps=0.0)


# --------------------------------------------------------------------------- the link
class JsonPhysicsLink:
    """A UDP server on `host`:`port` that is the physics of one ArduPilot SITL: for each new servo
    frame it applies ``controls(pwm)`` to `aircraft`, steps it (see the module docstring), and
    replies with its state in `frame` (which must be ArduPilot's home, see `sitl_home`).
    `controls` is `plane_controls` (a ControlCommand) or, for an ``Aircraft(..., per_motor=True)``,
    `copter_controls` (a MotorCommand).

    `first_frame_timeout_s` (wall clock) bounds the wait for ArduPilot's first frame (its boot),
    `frame_timeout_s` the silence after that; either raises SimError. `on_frame(frame, truth)`,
    if given, is called after each step with the frame and the state sent back. Counters:
    `frames` (new frames stepped), `repeats` (re-sent frames answered again), `gaps` (frames
    missing in the count). Use as a context manager, or call `close()`; `serve_background()` runs
    `serve` on a thread, whose error `close()` (or `check()`) raises."""

    def __init__(self, aircraft: Aircraft, frame: LocalFrame, port: int = BASE_PORT, *, host: str = "127.0.0.1",
                 controls: Callable[[Sequence[int]], ControlCommand | MotorCommand] = plane_controls, first_frame_timeout_s: float = 60.0,
                 frame_timeout_s: float = 5.0, on_frame: Callable[[ServoFrame, TruthState], None] | None = None) -> None:
        if not (first_frame_timeout_s > 0 and frame_timeout_s > 0):
            raise ConfigError(f"JsonPhysicsLink: timeouts must be > 0 s, got {first_frame_timeout_s}, {frame_timeout_s}")
        self.aircraft, self.frame, self.controls, self.on_frame = aircraft, frame, controls, on_frame
        self.first_frame_timeout_s, self.frame_timeout_s = first_frame_timeout_s, frame_timeout_s
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise SimError(f"JsonPhysicsLink: cannot listen on UDP {host}:{port} ({exc}); another physics or SITL link holds it?") from None
        self.address = self._sock.getsockname()
        self.frames = self.repeats = self.gaps = 0
        self.last_frame: ServoFrame | None = None
        self.last_truth: TruthState | None = None
        self._reply = b""
        self._sender = None
        self.time_s = 0.0
        self.held: TruthState | None = None  # while set, `handle` sends this state and does not step
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None

    @property
    def physics_time_s(self) -> float:
        """Physics seconds served so far (the timestamp of the last reply)."""
        return self.time_s

    # -- one frame at a time
    def _wait(self, timeout_s: float) -> tuple[bytes, tuple] | None:
        ready, _, _ = select.select([self._sock], [], [], timeout_s)
        return self._sock.recvfrom(4096) if ready else None

    def accept(self, data: bytes, sender) -> ServoFrame | None:
        """Check one datagram from `sender`: a re-sent frame is answered again with the last
        reply (None returned); a new one is returned for the caller to step and `reply` to."""
        frame = parse_servo_frame(data)
        last = self.last_frame
        if last is not None and frame.frame_count == last.frame_count:
            self.repeats += 1  # ArduPilot did not get our reply in time and asks again
            if self._reply:
                self._sock.sendto(self._reply, sender)
            return None
        if last is not None and frame.frame_count < last.frame_count:
            raise SimError(f"ardupilot_json: frame_count went back from {last.frame_count} to {frame.frame_count}: "
                           "ArduPilot SITL restarted; start a new aircraft and link")
        if frame.frame_rate <= 0:
            raise SimError(f"ardupilot_json: servo frame {frame.frame_count} asks for frame_rate {frame.frame_rate} Hz")
        if last is not None:
            self.gaps += frame.frame_count - last.frame_count - 1
        self.last_frame, self._sender = frame, sender
        return frame

    def steps_for(self, frame: ServoFrame) -> int:
        """JSBSim steps one frame stands for: its period in aircraft steps, at least one."""
        return max(1, round(1.0 / (frame.frame_rate * self.aircraft.dt)))

    def receive(self) -> ServoFrame:
        """Block until ArduPilot's next new servo frame and return it (re-sent ones are answered
        on the way); SimError after the module's timeouts (wall clock) without one."""
        heard = time.monotonic()
        while True:
            got = self._wait(0.2)
            if got is None:
                self._check_silence(heard)
                continue
            heard = time.monotonic()
            frame = self.accept(*got)
            if frame is not None:
                return frame

    def _check_silence(self, heard: float) -> None:
        limit = self.first_frame_timeout_s if self.last_frame is None else self.frame_timeout_s
        silent = time.monotonic() - heard
        if silent > limit:
            what = ("no servo frame from ArduPilot" if self.last_frame is None
                    else f"ArduPilot stopped sending servo frames after frame_count {self.last_frame.frame_count}")
            raise SimError(f"ardupilot_json: {what} for {silent:.1f} s (wall clock) on UDP {self.address[0]}:{self.address[1]}")

    def reply(self, truth: TruthState, dt_s: float) -> None:
        """Answer the last new frame with `truth`, `dt_s` physics seconds after the last reply."""
        if self.last_frame is None:
            raise SimError("ardupilot_json: reply before any servo frame")
        self.time_s += dt_s
        self._reply = physics_reply(truth, self.time_s)
        self._sock.sendto(self._reply, self._sender)
        self.last_truth = truth
        self.frames += 1
        if self.on_frame is not None:
            self.on_frame(self.last_frame, truth)

    def handle(self, data: bytes, sender) -> bool:
        """Answer one datagram from `sender`; True if it was a new frame (the physics stepped).
        With `held` set, the aircraft is not stepped: the held state is sent, time advancing."""
        frame = self.accept(data, sender)
        if frame is None:
            return False
        n = self.steps_for(frame)
        if self.held is not None:
            self.reply(self.held, n * self.aircraft.dt)
            return True
        self.aircraft.apply(self.controls(frame.pwm))
        self.aircraft.step(n)
        self.reply(self.aircraft.state(self.frame), n * self.aircraft.dt)
        return True

    # -- serving
    def serve(self, seconds: float | None = None, *, until: Callable[[], bool] | None = None) -> int:
        """Serve frames until `seconds` more of physics time have passed, or `until()` is true
        (checked after each datagram and at least every 0.2 s), or `close()`; returns the number
        of new frames. SimError if ArduPilot sends nothing for the timeouts."""
        if seconds is None and until is None:
            raise ConfigError("JsonPhysicsLink.serve: give seconds, until, or both")
        end = None if seconds is None else self.physics_time_s + seconds
        start_frames = self.frames
        heard = time.monotonic()
        while not self._stop.is_set():
            if end is not None and self.physics_time_s >= end - 1e-9:
                break
            if until is not None and until():
                break
            got = self._wait(0.2)
            if got is None:
                self._check_silence(heard)
                continue
            heard = time.monotonic()
            self.handle(*got)
        return self.frames - start_frames

    def serve_background(self, seconds: float | None = None, *, until: Callable[[], bool] | None = None) -> threading.Thread:
        """Run `serve` on a daemon thread (until `close()` if neither `seconds` nor `until`)."""
        if self._thread is not None:
            raise SimError("JsonPhysicsLink.serve_background: already serving")

        def run() -> None:
            try:
                self.serve(seconds, until=until or (lambda: False))
            except BaseException as exc:  # handed to the caller's thread by check()/close()
                self._error = exc

        self._thread = threading.Thread(target=run, name="ardupilot-json-physics", daemon=True)
        self._thread.start()
        return self._thread

    def stop_background(self) -> None:
        """Stop the background server and keep the socket (the caller serves on with `receive`
        and `reply`); raise the server's error, if it failed."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                raise SimError("ardupilot_json: the background server did not stop within 5 s")
            self._thread = None
            self._stop.clear()
        self.check()

    def check(self) -> None:
        """Raise the background server's error, if it failed."""
        if self._error is not None:
            raise self._error

    @property
    def serving(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """Stop serving, close the socket; raise the background server's error, if any."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._sock.close()
        self.check()

    def __enter__(self) -> JsonPhysicsLink:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # do not hide the caller's exception behind ours
            try:
                self.close()
            except BaseException:
                pass
