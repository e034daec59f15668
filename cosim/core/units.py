"""Every quantity with a unit is parsed here, and only here.

Sizes follow the paper's bandwidth sense: 1 Mb = 10**6 bit, lowercase ``b`` is a
bit and uppercase ``B`` a byte, prefixes are decimal (k = 10**3, M = 10**6,
G = 10**9). Results are in SI base units: metres, seconds, bits, bits per second,
radians, hertz, metres per second.
"""

from __future__ import annotations

import math
import re

from cosim.core.errors import UnitError

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PATTERN = re.compile(rf"^\s*({_NUMBER})\s*([A-Za-z/%]+)\s*$")

_PREFIX = {"": 1.0, "k": 1e3, "K": 1e3, "M": 1e6, "G": 1e9}

DISTANCE = {"m": 1.0, "km": 1e3, "cm": 1e-2, "mm": 1e-3}
DURATION = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "min": 60.0, "h": 3600.0}
ANGLE = {"deg": math.pi / 180.0, "rad": 1.0}
FREQUENCY = {"Hz": 1.0, "kHz": 1e3, "MHz": 1e6, "GHz": 1e9}
SPEED = {"m/s": 1.0, "km/h": 1.0 / 3.6}
POWER = {"dBm": 1.0}  # kept in dBm: link budgets add decibels
GAIN = {"dB": 1.0}
SIZE = {f"{p}{u}": _PREFIX[p] * (8.0 if u == "B" else 1.0)
        for p in ("", "k", "K", "M", "G") for u in ("b", "B")}
RATE = {f"{p}bps": _PREFIX[p] for p in ("", "k", "M", "G")}

KINDS: dict[str, dict[str, float]] = {
    "distance": DISTANCE,
    "duration": DURATION,
    "angle": ANGLE,
    "frequency": FREQUENCY,
    "speed": SPEED,
    "size": SIZE,
    "rate": RATE,
    "power": POWER,
    "gain": GAIN,
}


def _accepted(kind: str) -> str:
    return ", ".join(KINDS[kind])


def parse(text: object, kind: str) -> float:
    """Parse ``"70m"``/``"100ms"``/``"0.5Mb"``... into the SI base unit of ``kind``.

    Raises UnitError naming the accepted forms when the text has no unit, an
    unknown one, or is not finite.
    """
    if kind not in KINDS:
        raise KeyError(kind)
    units = KINDS[kind]
    if isinstance(text, bool) or not isinstance(text, (str, int, float)):
        raise UnitError(f"expected a {kind} such as '1{next(iter(units))}', got {text!r}")
    if isinstance(text, (int, float)):
        if text == 0:
            return 0.0
        raise UnitError(f"{text!r} has no unit; write a {kind} with one of: {_accepted(kind)}")
    if re.fullmatch(rf"\s*{_NUMBER}\s*", text):
        raise UnitError(f"{text!r} has no unit; write a {kind} with one of: {_accepted(kind)}")
    match = _PATTERN.match(text)
    if not match or match.group(2) not in units:
        raise UnitError(f"{text!r} is not a {kind}; accepted units: {_accepted(kind)}")
    value = float(match.group(1)) * units[match.group(2)]
    if not math.isfinite(value):
        raise UnitError(f"{text!r} is not finite")
    return value


def distance_m(text: object) -> float:
    return parse(text, "distance")


def duration_s(text: object) -> float:
    return parse(text, "duration")


def size_bits(text: object) -> float:
    return parse(text, "size")


def rate_bps(text: object) -> float:
    return parse(text, "rate")


def budget_bits(text: object, frame_rate_hz: float) -> float:
    """A per-message bandwidth budget: a size (``0.5Mb``) or a rate (``5Mbps``) per frame."""
    if isinstance(text, str) and text.strip().endswith("bps"):
        return rate_bps(text) / frame_rate_hz
    try:
        return size_bits(text)
    except UnitError:
        raise UnitError(
            f"{text!r} is not a bandwidth; write a message size ({_accepted('size')}) "
            f"or a rate ({_accepted('rate')})"
        ) from None


def format_bits(bits: float) -> str:
    """Human form in the paper's unit: ``0.416Mb``."""
    return f"{bits / 1e6:.3g}Mb"
