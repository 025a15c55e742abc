"""One exception tree for the whole project.

Every message names the file, the field path or the value that is wrong, and what was
expected, so a user can fix their input without reading our code.
"""

from __future__ import annotations


class OrthonavError(Exception):
    """Base of every error orthonav raises on purpose."""


class ConfigError(OrthonavError):
    """A scenario, route, option or parameter is invalid."""


class MapError(OrthonavError):
    """A map file is missing, unreadable, not georeferenced, or a query falls off it."""


class SimError(OrthonavError):
    """The simulated world failed: unknown aircraft, trim failure, left the map."""


class MatcherError(OrthonavError):
    """A matcher could not be built or run."""


class WeightsError(MatcherError):
    """A weights file is missing, corrupt, or does not fit the model."""


class MeasurementError(OrthonavError):
    """A measurement is malformed (wrong shape, NaN, non-monotonic time)."""


class EstimatorError(OrthonavError):
    """An estimator was misconfigured (runtime failures become a `failed` status instead)."""


class LogError(OrthonavError):
    """A recording or log file is missing, truncated or malformed."""


class MetricsError(OrthonavError):
    """Inputs to a metric are inconsistent (lengths, NaN, non-monotonic time, empty)."""
