"""Named random streams: one scenario seed, one independent Generator per consumer.

Streams are derived from `SeedSequence(seed)` with a spawn key computed from the consumer's
name (a stable hash, not Python's salted `hash`), so adding a sensor never changes the noise
of another one, and the same seed gives the same numbers on any machine or backend.
"""

from __future__ import annotations

import hashlib

import numpy as np

from orthonav.nav.errors import ConfigError


def stream_key(name: str) -> tuple[int, ...]:
    """Stable spawn key for a stream name."""
    digest = hashlib.sha256(name.encode("utf-8")).digest()
    return tuple(int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4))


def rng_for(seed: int, name: str) -> np.random.Generator:
    """The Generator of stream `name` under scenario `seed`."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    if not name:
        raise ConfigError("rng stream name must not be empty")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=stream_key(name))))
