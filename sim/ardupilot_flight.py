"""A flight whose physics steps are paced by ArduPilot SITL: the runner's `FlightSim`, with the
aircraft's controls handed to ArduPilot's servo outputs once it flies.

The runner steps a flight one JSBSim step at a time (`step()`, `truth`, `t`, `aircraft`,
`frame`). `ArduPilotFlight` keeps that interface and puts ArduPilot's JSON physics link
(`sim.ardupilot_json`) underneath it: before the first step of each servo frame it waits for
the frame, after the last step of the frame it replies with the state, so ArduPilot's clock and
ours advance in lockstep and ArduPilot's own sensors (IMU, baro, compass, airspeed) simulate
from the aircraft the camera renders. Until `hand_over()` the route's built-in autopilot flies
(ArduPilot boots, aligns and arms meanwhile, its outputs unused), or, given `idle`, that command
is held (a multirotor flown per motor waits on the ground with its motors stopped: the built-in
autopilot's stick-and-collective command cannot drive it); from then on ArduPilot's PWM drives
the controls (`controls`: `plane_controls`, or `copter_controls` for a per-motor multirotor).
While ArduPilot starts (before the runner's first step) `hold()` serves it the start state held
still in a background thread.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from orthonav.nav.errors import SimError
from orthonav.nav.messages import TruthState
from orthonav.sim.aircraft import MotorCommand
from orthonav.sim.ardupilot_json import JsonPhysicsLink, held_state, plane_controls
from orthonav.sim.autopilot import ControlCommand
from orthonav.sim.flight import FlightSim

Command = ControlCommand | MotorCommand  # what drives the aircraft: sticks and throttle, or one per motor


class ArduPilotFlight:
    """`flight` (its aircraft, frame and built-in autopilot) stepped in lockstep with ArduPilot
    through `link` (which must serve `flight.aircraft` in `flight.frame`). `idle`, if given, is
    applied instead of the built-in autopilot until the hand-over (required for an aircraft
    flown per motor)."""

    def __init__(self, flight: FlightSim, link: JsonPhysicsLink,
                 controls: Callable[[Sequence[int]], Command] = plane_controls, idle: Command | None = None) -> None:
        if link.aircraft is not flight.aircraft:
            raise SimError("ArduPilotFlight: the JSON link serves another aircraft than the flight's")
        if idle is None and flight.aircraft.per_motor:
            raise SimError(f"ArduPilotFlight: {flight.aircraft.spec.name} is flown per motor, which the built-in autopilot "
                           "cannot do; give the command to hold until the hand-over (idle=MotorCommand(...))")
        self.flight, self.link, self.controls, self.idle = flight, link, controls, idle
        self.aircraft, self.frame = flight.aircraft, flight.frame
        self.in_control = False          # ArduPilot's outputs drive the aircraft
        self.handed_over_t: float | None = None
        self.hold_s = 0.0                # ArduPilot's clock at our t = 0 (its boot, held)
        self._left = 0                   # JSBSim steps left in the current servo frame
        self._pwm: tuple[int, ...] = ()

    @property
    def truth(self) -> TruthState:
        return self.flight.truth

    @property
    def t(self) -> float:
        return self.flight.t

    # -- before the run
    def hold(self) -> None:
        """Serve ArduPilot the start state held still (`held_state`) in the background, until
        `release()`: SITL boots and is configured against it."""
        self.link.held = held_state(self.flight.truth)
        self.link.serve_background()

    def release(self) -> None:
        """Stop the background hold; the runner's steps serve ArduPilot from now on."""
        if not self.link.serving:
            self.link.check()
            raise SimError("ArduPilotFlight.release: the hold is not being served (SITL stopped?)")
        self.link.stop_background()
        self.link.held = None
        self.hold_s = self.link.physics_time_s

    def hand_over(self) -> None:
        """ArduPilot's servo outputs drive the aircraft from the next servo frame on."""
        if not self.in_control:
            self.in_control, self.handed_over_t = True, self.flight.t

    # -- the run
    def step(self) -> TruthState:
        """One JSBSim step, waiting for ArduPilot's servo frame before the first step of each
        frame and answering it after the last; the truth after the step."""
        link = self.link
        if self._left == 0:
            frame = link.receive()
            self._left = link.steps_for(frame)
            self._pwm = frame.pwm
            if self.in_control:
                self.aircraft.apply(self.controls(self._pwm))
            elif self.idle is not None:
                self.aircraft.apply(self.idle)
        if self.in_control or self.idle is not None:
            self.aircraft.step()
            self.flight.n_steps += 1
            self.flight.truth = self.aircraft.state(self.frame)
        else:
            self.flight.step()
        self._left -= 1
        if self._left == 0:
            link.reply(self.flight.truth, link.steps_for(link.last_frame) * self.aircraft.dt)
        return self.flight.truth
