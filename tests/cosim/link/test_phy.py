"""The 802.11p PHY: airtime in whole OFDM symbols, and the NIST error-rate model's PER
against SINR, frame length and MCS, checked against the model's published points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hypothesis import given, strategies as st

from cosim.core.config import DOT11P_RATES_BPS
from cosim.link import phy

RATES = [m.rate_bps for m in phy.MCS_TABLE]


def test_a_1398_byte_fragment_airtime_at_6_mbps_by_hand():
    """1,398 B of payload + a 30 B MAC header: 16 + 11,424 + 6 = 11,446 bits over 48 data
    bits per QPSK 1/2 symbol is 238.46, so 239 symbols of 8 us after the 40 us PLCP."""
    assert phy.data_symbols((1398 + 30) * 8, 6e6) == 239
    assert phy.airtime_s((1398 + 30) * 8, 6e6) == pytest.approx(40e-6 + 239 * 8e-6, abs=1e-15)
    # one bit more than a whole symbol holds costs a whole symbol
    full = 48 * 10 - 22
    assert phy.data_symbols(full, 6e6) == 10 and phy.data_symbols(full + 1, 6e6) == 11
    # 27 Mbps: 216 bits per symbol, 53 symbols for the same frame
    assert phy.data_symbols((1398 + 30) * 8, 27e6) == math.ceil(11446 / 216) == 53


def test_the_mcs_table_is_the_rates_the_scenarios_accept():
    assert tuple(RATES) == DOT11P_RATES_BPS
    for m in phy.MCS_TABLE:   # N_DBPS = rate x 8 us symbol
        assert m.data_bits_per_symbol == pytest.approx(m.rate_bps * phy.SYMBOL_S)
    with pytest.raises(ValueError):
        phy.mcs_for(5e6)


@pytest.mark.parametrize("size_bytes, rate_bps, published_db", [
    (300, 6e6, 6.5), (1434, 6e6, 7.0), (1434, 27e6, 22.6)])
def test_sinr_for_10_percent_per_matches_the_nist_models_published_points(
        size_bytes, rate_bps, published_db):
    """The points quoted for the NIST model (AWGN, as ns-3 and Veins compute it) to the
    0.1 dB they are quoted at."""
    assert phy.sinr_for_per(0.1, size_bytes * 8, rate_bps) == pytest.approx(published_db,
                                                                              abs=0.1)


def test_per_has_no_floor_and_tends_to_one_at_low_sinr():
    assert phy.packet_error_rate(40.0, 1398 * 8, 27e6) < 1e-12
    assert phy.packet_error_rate(20.0, 1398 * 8, 6e6) < 1e-12
    assert phy.packet_error_rate(-5.0, 300 * 8, 3e6) > 0.999
    assert phy.packet_error_rate(0.0, 300 * 8, 6e6) == pytest.approx(1.0)   # equal-power collision


@given(sinr=st.floats(-5, 35), step=st.floats(0.1, 5), bits=st.integers(100, 20_000),
       rate=st.sampled_from(RATES))
def test_per_falls_as_sinr_grows(sinr, step, bits, rate):
    assert phy.packet_error_rate(sinr + step, bits, rate) <= phy.packet_error_rate(sinr, bits, rate)


@given(sinr=st.floats(-5, 35), bits=st.integers(100, 20_000), extra=st.integers(1, 10_000),
       rate=st.sampled_from(RATES))
def test_per_rises_with_frame_length(sinr, bits, extra, rate):
    longer = phy.packet_error_rate(sinr, bits + extra, rate)
    assert longer >= phy.packet_error_rate(sinr, bits, rate)


def test_per_rises_with_frame_length_strictly_in_the_waterfall():
    short, long_ = phy.packet_error_rate(6.6, [300 * 8, 1398 * 8], 6e6)
    assert 0.05 < short < long_ < 0.5


@pytest.mark.parametrize("bits", [300 * 8, 1398 * 8])
def test_higher_mcs_order_needs_more_sinr(bits):
    """The SINR for 10 % PER rises with every step of the MCS ladder, and a given SINR
    in the waterfall of 6 Mbps loses more at each higher rate."""
    need = [phy.sinr_for_per(0.1, bits, r) for r in RATES]
    assert all(a < b for a, b in zip(need, need[1:])), need
    at_6 = [float(phy.packet_error_rate(need[2], bits, r)) for r in RATES]
    assert all(a <= b for a, b in zip(at_6, at_6[1:])) and at_6[3] > 0.99


def test_per_is_vectorised_and_matches_scalar_calls():
    sinr = np.array([3.0, 7.0, 12.0, 25.0])
    bits = np.array([2400.0, 11184.0, 800.0, 11184.0])
    together = phy.packet_error_rate(sinr, bits, 12e6)
    alone = [float(phy.packet_error_rate(s, b, 12e6)) for s, b in zip(sinr, bits)]
    np.testing.assert_allclose(together, alone, rtol=1e-12)
