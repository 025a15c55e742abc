"""Wind and turbulence settings, applied through JSBSim's own atmosphere model.

JSBSim's MIL-F-8785C turbulence ("milspec", `atmosphere/turb-type` 3) is driven by the
FDM's random generator, which `simulation/randomseed` seeds: the same seed gives the same
gusts (tests/sim/test_aircraft.py checks it). Below 1000 ft AGL — where orthonav flies — the
model's intensity comes only from the wind speed at 20 ft (σ_w = 0.1·W20); above 2000 ft from
the severity index. The named levels set both to MIL-F-8785C's light/moderate/severe values.
"""

from __future__ import annotations

from dataclasses import dataclass

from orthonav.nav.errors import ConfigError
from orthonav.nav.validate import finite, non_negative

# name -> (probability-of-exceedance index for high altitude, wind speed at 20 ft in m/s)
# MIL-F-8785C §3.7.2.1: W20 = 15 / 30 / 45 kt for light / moderate / severe.
TURBULENCE_LEVELS: dict[str, tuple[int, float]] = {
    "none": (0, 0.0),
    "light": (3, 7.7),
    "moderate": (4, 15.4),
    "severe": (6, 23.2),
}


@dataclass(frozen=True)
class Wind:
    """A steady wind (the direction it blows *towards*, NED m/s) plus optional turbulence.

    `windspeed_at_20ft_mps`, when given, overrides the level's W20 (the low-altitude
    turbulence intensity)."""

    north_mps: float = 0.0
    east_mps: float = 0.0
    down_mps: float = 0.0
    turbulence: str = "none"
    windspeed_at_20ft_mps: float | None = None

    def __post_init__(self) -> None:
        for name in ("north_mps", "east_mps", "down_mps"):
            object.__setattr__(self, name, finite(getattr(self, name), f"wind.{name}", ConfigError))
        if self.turbulence not in TURBULENCE_LEVELS:
            raise ConfigError(
                f"wind.turbulence: unknown level {self.turbulence!r}; expected one of {sorted(TURBULENCE_LEVELS)}"
            )
        if self.windspeed_at_20ft_mps is not None:
            w20 = non_negative(self.windspeed_at_20ft_mps, "wind.windspeed_at_20ft_mps", ConfigError)
            object.__setattr__(self, "windspeed_at_20ft_mps", w20)

    @property
    def severity_index(self) -> int:
        return TURBULENCE_LEVELS[self.turbulence][0]

    @property
    def w20_mps(self) -> float:
        """Wind speed at 20 ft that sets the low-altitude turbulence intensity (0 = off)."""
        if self.turbulence == "none":
            return 0.0
        if self.windspeed_at_20ft_mps is not None:
            return self.windspeed_at_20ft_mps
        return TURBULENCE_LEVELS[self.turbulence][1]
