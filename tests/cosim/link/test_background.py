"""Background V2X traffic: periodic beacons with a phase per station, and what they do
to the cooperative messages' medium."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.link.background import BEACON_QUEUE, beacons
from cosim.link.channel import Channel, Latency, NoLoss, Offer
from cosim.link.medium import Medium

STATIONS = [(100 + i, np.array([10.0 * i, 5.0, 1.6]), None) for i in range(6)]


def frame_beacons(frame: int, rate_hz: float = 10.0):
    return beacons(seed=3, frame=frame, time_s=0.1 * frame, frame_s=0.1, stations=STATIONS,
                   size_min_bits=300 * 8, size_max_bits=800 * 8, rate_hz=rate_hz)


def test_at_10_hz_every_station_beacons_once_a_frame_at_its_own_offset():
    frames = [frame_beacons(f) for f in range(20)]
    for offers in frames:
        assert sorted(o.sender for o in offers) == [s + BEACON_QUEUE for s, _, _ in STATIONS]
        for o in offers:
            assert len(o.fragment_bits) == 1 and 0 <= o.ready_s[0] < 0.1
            assert 300 * 8 <= o.fragment_bits[0] <= 800 * 8 and o.fragment_bits[0] % 8 == 0
    offsets = np.array([[o.ready_s[0] for o in offers] for offers in frames])   # (F, S)
    np.testing.assert_allclose(offsets, np.broadcast_to(offsets[0], offsets.shape), atol=1e-9)
    assert len(set(np.round(offsets[0], 9))) == len(STATIONS)   # phases differ
    sizes = np.array([[o.fragment_bits[0] for o in offers] for offers in frames])
    assert len(np.unique(sizes)) > 20                          # sizes drawn per frame
    assert [o.fragment_bits.tolist() for o in frame_beacons(7)] == [
        o.fragment_bits.tolist() for o in frames[7]]           # a pure function of its ids


@pytest.mark.parametrize("rate_hz, per_frame", [(5.0, 0.5), (20.0, 2.0)])
def test_other_rates_send_their_share_of_beacons(rate_hz, per_frame):
    counts = [sum(len(o.fragment_bits) for o in frame_beacons(f, rate_hz)) for f in range(40)]
    assert np.mean(counts) == pytest.approx(per_frame * len(STATIONS))


def test_beacons_load_the_medium_delay_the_messages_and_raise_the_cbr():
    chan = Channel(seed=5, loss=NoLoss(), latency=Latency(0.0, 0.0), deadline_s=1.0)
    message = [Offer(1, np.array([30.0, 0.0, 1.9]), np.full(20, 1398 * 8.0))]
    common = dict(frame=2, capture_s=0.2, receiver=0, receiver_position_m=np.zeros(3),
                  offers=message)
    quiet = chan.transmit(**common)
    busy = chan.transmit(**common, background=frame_beacons(2))
    assert len(busy.outcomes) == 1 and busy.background_frames == len(STATIONS)
    assert busy.cbr > quiet.cbr > 0.3
    finish = lambda d: np.nanmax(d.outcomes[0].arrival_s)   # noqa: E731
    assert finish(busy) > finish(quiet)
    # the CBR of the quiet frame by hand: 20 frames of the ITS-G5 stack, nothing else
    medium = Medium()
    assert quiet.cbr == pytest.approx(20 * float(medium.airtime_s(1398 * 8.0)) / 0.1)
