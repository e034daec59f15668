"""Map fragments: whole cells with their indices, each fragment read alone, losses as gaps."""

import numpy as np
import pytest

from cosim.core.errors import PacketError
from cosim.scene.world import pose_matrix
from cosim.wire import Reassembler
from cosim.wire.maps import (MAP_OVERHEAD_BYTES, cell_bytes, cells_per_fragment, fit_cells,
                             map_bits, map_packets, read_map_packet)

POSE = pose_matrix(123.4, -56.7, 1.9, 0.7)
SIDE, CELL_M = 32, 3.2


def a_map(channels: int = 64, seed: int = 0) -> np.ndarray:
    """(S*S, C) a ReLU map as stage 1 makes it: non-negative, mostly zeros."""
    rng = np.random.default_rng(seed)
    return np.maximum(rng.normal(0.0, 1.0, (SIDE * SIDE, channels)), 0.0).astype(np.float32)


def packets(features, indices, precision="fp32", mtu=1398, message_id=9):
    return map_packets(3, 41, 12.3, POSE, features, indices, side=SIDE, cell_m=CELL_M,
                       precision=precision, message_id=message_id, mtu_bytes=mtu)


def held_map(received, channels):
    """The ego's view of one message: the cells that arrived, zero elsewhere."""
    out = np.zeros((SIDE * SIDE, channels), np.float32)
    out[received.packet.indices] = received.packet.features
    return out


@pytest.mark.parametrize("precision, tolerance", [("fp32", 0.0), ("fp16", 2e-3), ("int8", 1 / 127)])
def test_a_map_round_trips_at_each_precision(precision, tolerance):
    features = a_map(256)
    sent = packets(features, np.arange(SIDE * SIDE), precision)
    assert all(len(p) <= 1398 for p in sent)
    assert 8 * sum(map(len, sent)) == map_bits(SIDE * SIDE, 256, precision, 1398)
    (got,), rejected = _reassembled(sent)
    assert got.layout == "map" and got.k == SIDE * SIDE and len(got.indices) == SIDE * SIDE
    np.testing.assert_array_equal(np.sort(got.indices), np.arange(SIDE * SIDE))
    peak = np.abs(features).max(axis=1, keepdims=True)
    error = np.abs(held_map(got, 256) - features)
    assert (error <= tolerance * np.maximum(peak, 1.0) + 1e-7).all()
    np.testing.assert_allclose(got.packet.pose, POSE, atol=1e-3)
    assert got.packet.timestamp_s == pytest.approx(12.3) and got.packet.side == SIDE
    assert got.packet.cell_m == pytest.approx(CELL_M)


def test_a_map_with_fragments_lost_is_the_original_on_the_cells_that_arrived_and_zero_elsewhere():
    features = a_map(64, seed=1)
    sent = packets(features, np.arange(SIDE * SIDE))
    rng = np.random.default_rng(2)
    kept = [p for p in sent if rng.random() > 0.3]
    assert 0 < len(kept) < len(sent)
    (got,), _ = _reassembled(kept[::-1])            # any order
    arrived = np.zeros(SIDE * SIDE, bool)
    arrived[got.indices] = True
    view = held_map(got, 64)
    np.testing.assert_array_equal(view[arrived], features[arrived])
    assert not view[~arrived].any()
    per = cells_per_fragment(64, "fp32", 1398)
    assert arrived.sum() == sum((len(p) - MAP_OVERHEAD_BYTES) // cell_bytes(64, "fp32") for p in kept)
    assert got.k == SIDE * SIDE and got.fragments == len(kept) and per == 5


def test_each_fragment_decodes_alone():
    features = a_map(64, seed=3)
    order = np.random.default_rng(4).permutation(SIDE * SIDE)[:40]
    for p in packets(features[order], order):
        cells = read_map_packet(p).cells
        np.testing.assert_array_equal(features[cells.indices], cells.features)
        assert cells.agent_id == 3 and cells.frame == 41 and cells.sent == 40


def test_the_budget_is_never_exceeded_and_one_cell_more_would():
    for channels, precision in ((256, "fp32"), (256, "fp16"), (64, "int8"), (4, "fp32")):
        for budget in (0, 5_000, 50_000, 100_000, 1e6, 2e6, 1e9):
            n, bits = fit_cells(budget, SIDE * SIDE, channels, precision, 1398)
            assert bits <= budget and bits == map_bits(n, channels, precision, 1398)
            if n < SIDE * SIDE:
                assert map_bits(n + 1, channels, precision, 1398) > budget


def test_a_fp32_cell_of_256_channels_travels_one_a_packet():
    assert cells_per_fragment(256, "fp32", 1398) == 1
    assert cells_per_fragment(256, "fp16", 1398) == 2
    assert cells_per_fragment(256, "int8", 1398) == 5
    assert map_bits(1024, 256, "fp32", 1398) == 8 * 1024 * (1026 + 44)


def test_damaged_or_contradicting_fragments_are_refused():
    features = a_map(64, seed=5)[:20]
    good = packets(features, np.arange(20))
    flipped = bytearray(good[0])
    flipped[40] ^= 0x10
    with pytest.raises(PacketError, match="checksum"):
        read_map_packet(bytes(flipped))
    with pytest.raises(PacketError, match="length"):
        read_map_packet(good[0][:-3])
    bad = features.copy()
    bad[2, 1] = np.nan
    with pytest.raises(PacketError, match="finite"):
        packets(bad, np.arange(20))
    with pytest.raises(PacketError, match="distinct"):
        packets(features[:3], np.array([1, 1, 2]))
    # a fragment of another message's context under the same id overlaps nothing but disagrees
    other = map_packets(3, 42, 12.4, POSE, features[:5], np.arange(100, 105), side=SIDE,
                        cell_m=CELL_M, precision="fp32", message_id=9, mtu_bytes=1398)
    r = Reassembler()
    r.add(good[0], sender=3)
    with pytest.raises(PacketError, match="contradicts"):
        r.add(other[0], sender=3)
    r.add(good[0], sender=3)                      # the same fragment again: a duplicate
    (got,) = r.finish()
    assert got.duplicates == 1 and len(got.indices) == len(read_map_packet(good[0]).cells.indices)


def _reassembled(sent):
    r = Reassembler()
    rejected = 0
    for p in sent:
        try:
            r.add(p, sender=3)
        except PacketError:
            rejected += 1
    return r.finish(), rejected
