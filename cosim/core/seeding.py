"""One seeded tree of random streams: every draw in a run comes from here.

A stream is named by the run seed and a path of keys (``"lidar", frame, vehicle``),
so it does not depend on the order in which streams are asked for, and two methods
compared in one run can be handed the very same stream.
"""

from __future__ import annotations

import hashlib

import numpy as np


def _key_int(key: object) -> int:
    if isinstance(key, (int, np.integer)) and key >= 0:
        return int(key)
    digest = hashlib.blake2b(repr(key).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def stream(seed: int, *keys: object) -> np.random.Generator:
    """A generator for (seed, *keys): the same keys always give the same draws."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        [int(seed), *(_key_int(k) for k in keys)])))
