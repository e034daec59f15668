import math

import pytest
from hypothesis import given, strategies as st

from cosim.core import units
from cosim.core.errors import UnitError


@pytest.mark.parametrize("text, kind, expected", [
    ("70m", "distance", 70.0),
    ("0.2km", "distance", 200.0),
    ("100ms", "duration", 0.1),
    ("40us", "duration", 40e-6),
    ("0.5Mb", "size", 500_000.0),
    ("52KB", "size", 416_000.0),
    ("52kB", "size", 416_000.0),
    ("1.398kB", "size", 11_184.0),
    ("1Gb", "size", 1e9),
    ("6Mbps", "rate", 6e6),
    ("27 Mbps", "rate", 27e6),
    ("15deg", "angle", math.radians(15)),
    ("10Hz", "frequency", 10.0),
    ("50km/h", "speed", 50 / 3.6),
    ("23dBm", "power", 23.0),
    (0, "distance", 0.0),
])
def test_parse_accepts(text, kind, expected):
    assert units.parse(text, kind) == pytest.approx(expected)


@pytest.mark.parametrize("text, kind", [
    ("70", "distance"),        # no unit
    (70, "distance"),          # a bare number is ambiguous
    ("0.5MB/s", "size"),
    ("0.5mb", "size"),         # m is not a prefix: milli-bits make no sense
    ("5Mbps", "size"),
    ("fast", "rate"),
    ("1e999m", "distance"),    # not finite
    (True, "distance"),
    (None, "duration"),
])
def test_parse_rejects_with_accepted_forms(text, kind):
    with pytest.raises(UnitError) as info:
        units.parse(text, kind)
    message = str(info.value)
    assert repr(text) in message or str(text) in message


def test_unit_error_lists_accepted_units():
    with pytest.raises(UnitError, match="Mb"):
        units.size_bits("3 parsecs")


def test_paper_bandwidth_check():
    # 50 queries x (256 features + 3 centre + 1 score) x 32 bit = 0.416 Mb
    assert 50 * (256 + 3 + 1) * 32 == units.size_bits("0.416Mb")


def test_budget_from_rate_uses_frame_rate():
    assert units.budget_bits("5Mbps", 10.0) == pytest.approx(0.5e6)
    assert units.budget_bits("0.5Mb", 10.0) == pytest.approx(0.5e6)
    with pytest.raises(UnitError, match="bandwidth"):
        units.budget_bits("5ms", 10.0)


@given(st.floats(min_value=1e-3, max_value=1e6, allow_nan=False))
def test_bytes_are_eight_bits(value):
    assert units.size_bits(f"{value!r}B") == pytest.approx(8 * units.size_bits(f"{value!r}b"))
