"""The shared medium: EDCA contention (AIFS, frozen backoff, same-slot collisions), the
scheduled ideal, and the capacity they leave per 100 ms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hypothesis import given, strategies as st

from cosim.link import phy
from cosim.link.medium import ACCESS_CATEGORIES, SIFS_S, SLOT_S, Medium, backoff_slots, contend

FRAGMENT_BITS = 1398 * 8


def test_contention_by_hand():
    """Backoffs A = [3, 1], B = [5, 2]: A goes after AIFS + 3 slots while B freezes at 2
    left; then A's next counter 1 ends first (B still has 2), then B goes alone."""
    aifs = SIFS_S + 6 * SLOT_S
    air_a, air_b = np.array([1e-3, 1e-3]), np.array([5e-4, 5e-4])
    s = contend([air_a, air_b], [np.array([3, 1]), np.array([5, 2])], aifs)
    t1 = aifs + 3 * SLOT_S
    t2 = t1 + 1e-3 + aifs + 1 * SLOT_S            # A's second: counter 1 against B's 2
    t3 = t2 + 1e-3 + aifs + 1 * SLOT_S            # B: 2 - 1 = 1 slot left
    t4 = t3 + 5e-4 + aifs + 2 * SLOT_S            # B's second: its fresh counter 2
    np.testing.assert_allclose(s.start_s[0], [t1, t2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(s.start_s[1], [t3, t4], rtol=0, atol=1e-15)
    np.testing.assert_allclose(s.end_s[1] - s.start_s[1], air_b, rtol=0, atol=1e-15)
    assert not np.concatenate(s.collided()).any()


def test_backoffs_ending_in_the_same_slot_collide_and_hold_the_air_for_the_longer():
    aifs = SIFS_S + 6 * SLOT_S
    s = contend([np.array([1e-3, 1e-3]), np.array([2e-3])], [np.array([4, 0]), np.array([4])],
                aifs)
    assert s.start_s[0][0] == s.start_s[1][0] == pytest.approx(aifs + 4 * SLOT_S)
    assert s.collided()[0].tolist() == [True, False] and s.collided()[1].tolist() == [True]
    # the medium stays busy until the longer frame ends
    assert s.start_s[0][1] == pytest.approx(s.end_s[1][0] + aifs)
    np.testing.assert_allclose(s.overlap_sum(np.array([1.0, 10.0]))[0], [10.0, 0.0])
    np.testing.assert_allclose(s.overlap_sum(np.array([1.0, 10.0]))[1], [1.0])


@given(sizes=st.lists(st.lists(st.integers(0, 12_000), min_size=0, max_size=12), min_size=1,
                      max_size=6),
       frame=st.integers(0, 50), category=st.sampled_from(sorted(ACCESS_CATEGORIES)))
def test_edca_schedules_are_valid(sizes, frame, category):
    """Frames of one sender go in order; two frames overlap only if they start in the
    same slot (then both are marked collided); every start follows an AIFS of idle air."""
    medium = Medium(access_category=category)
    bits = [np.array(s, float) for s in sizes]
    s = medium.schedule(bits, list(range(len(bits))), seed=7, frame=frame)
    for i, b in enumerate(bits):
        np.testing.assert_allclose(s.end_s[i] - s.start_s[i], medium.airtime_s(b), atol=1e-15)
        assert (np.diff(s.start_s[i]) > 0).all()
    start, end = np.concatenate(s.start_s), np.concatenate(s.end_s)
    event, collided = np.concatenate(s.event), np.concatenate(s.collided())
    for e in np.unique(event):
        mine = event == e
        assert np.ptp(start[mine]) == 0 and collided[mine].all() == (mine.sum() > 1)
        later = start > start[mine][0]
        assert (start[later] >= end[mine].max() + medium.aifs_s - 1e-12).all()
    assert (start >= medium.aifs_s - 1e-12).all()


def test_a_senders_backoffs_are_its_own_stream():
    a = backoff_slots(3, 10, 42, 20, 15)
    assert a.min() >= 0 and a.max() <= 15
    np.testing.assert_array_equal(backoff_slots(3, 10, 42, 5, 15), a[:5])     # a prefix
    assert backoff_slots(3, 11, 42, 20, 15).tolist() != a.tolist()
    assert backoff_slots(3, 10, 43, 20, 15).tolist() != a.tolist()


def test_scheduled_access_is_back_to_back_and_collision_free():
    medium = Medium(access="scheduled", order="sender_id")   # default: ITS-G5's 169 B
    s = medium.schedule([np.array([8000.0, 8000.0]), np.array([4000.0])], [1, 2], seed=0, frame=0)
    a, b = medium.airtime_s(8000.0), medium.airtime_s(4000.0)
    np.testing.assert_allclose(s.end_s[0], [a, a + b + a], atol=1e-15)
    np.testing.assert_allclose(s.end_s[1], [a + b], atol=1e-15)
    assert not np.concatenate(s.collided()).any()


def test_the_scheduled_ideal_waits_for_each_frames_hand_over():
    medium = Medium(access="scheduled", order="sender_id")
    a, b = medium.airtime_s(8000.0), medium.airtime_s(4000.0)
    ready = [np.array([0.0, 0.0]), np.array([0.05])]          # sender 2's turn comes first
    s = medium.schedule([np.array([8000.0, 8000.0]), np.array([4000.0])], [1, 2], seed=0,
                        frame=0, ready_s=ready)
    # turns: 1's first frame, then 2's (idle until it is handed over), then 1's second
    np.testing.assert_allclose(s.end_s[0], [a, 0.05 + b + a], atol=1e-15)
    np.testing.assert_allclose(s.end_s[1], [0.05 + b], atol=1e-15)
    np.testing.assert_allclose(s.start_s[1], [0.05], atol=1e-15)


def saturated(senders: int, frames: int = 300, access="edca") -> tuple[float, float]:
    """(fragments delivered collision-free per 100 ms, share of sent frames that collided),
    with a 30 B header as the published capacity figures assume."""
    medium = Medium(access=access, header_bits=240.0)
    got, collided, sent = 0, 0, 0
    for f in range(frames):
        s = medium.schedule([np.full(60, float(FRAGMENT_BITS))] * senders, list(range(senders)),
                            seed=1, frame=f)
        within = np.concatenate(s.end_s) <= 0.1
        hit = np.concatenate(s.collided())[within]
        got, collided, sent = got + (~hit).sum(), collided + hit.sum(), sent + within.sum()
    return got / frames, collided / sent


def test_capacity_per_100ms_with_access_and_collisions():
    """1,398 B fragments at 6 Mbps (1,952 us each): 51 back to back; one sender with AIFS
    (110 us) and a mean backoff of 7.5 slots gets 100 ms / 2,159.5 us = 46; four lose
    frames to same-slot collisions at Bianchi's rate for broadcast, 1 - (1 - 2/17)^3."""
    each = float(phy.airtime_s(FRAGMENT_BITS + 240, 6e6))
    assert saturated(4, access="scheduled") == (math.floor(0.1 / each), 0.0) == (51, 0.0)
    alone, none = saturated(1)
    assert none == 0.0 and alone == pytest.approx(0.1 / (each + 110e-6 + 7.5 * SLOT_S), abs=0.6)
    four, share = saturated(4)
    assert share == pytest.approx(1 - (1 - 2 / 17) ** 3, abs=0.03)
    assert 36 < four < 42 and four < alone


def test_a_frame_handed_over_later_waits_for_its_time_then_aifs_and_backoff():
    aifs = SIFS_S + 6 * SLOT_S
    s = contend([np.array([1e-3]), np.array([1e-3, 1e-3])],
                [np.array([2]), np.array([0, 3])], aifs,
                ready_s=[np.array([5e-3]), np.array([0.0, 0.0])])
    # B goes first (ready at once, backoff 0), then its second frame (backoff 3 slots);
    # A, handed over at 5 ms onto an idle medium, starts AIFS + 2 slots after that
    np.testing.assert_allclose(s.start_s[1], [aifs, aifs + 1e-3 + aifs + 3 * SLOT_S], atol=1e-15)
    np.testing.assert_allclose(s.start_s[0], [5e-3 + aifs + 2 * SLOT_S], atol=1e-15)
    assert not np.concatenate(s.collided()).any()


def test_counts_ending_within_one_slot_collide_and_one_slot_apart_do_not():
    aifs = SIFS_S + 6 * SLOT_S
    air = [np.array([1e-3]), np.array([1e-3])]
    near = contend(air, [np.array([4]), np.array([3])], aifs,
                   ready_s=[np.array([0.0]), np.array([0.5 * SLOT_S])])   # 0.5 slot apart
    assert near.collided()[0].tolist() == near.collided()[1].tolist() == [True]
    apart = contend(air, [np.array([4]), np.array([3])], aifs,
                    ready_s=[np.array([0.0]), np.array([2 * SLOT_S])])     # 1 slot apart
    assert not np.concatenate(apart.collided()).any()
    # the later one had counted 2 of its 3 slots when the first went on the air; it
    # counts the last after the medium is idle for AIFS again
    assert apart.start_s[1][0] == pytest.approx(apart.end_s[0][0] + aifs + 1 * SLOT_S)


def test_busy_share_by_hand():
    """[0, 1] and [0.5, 2] ms overlap (2 ms busy), [3, 4] ms adds 1, [9.5, 12] ms counts
    up to the 10 ms window: 3.5 ms of 10."""
    from cosim.link.medium import Schedule

    s = Schedule([np.array([0.0, 3e-3]), np.array([0.5e-3, 9.5e-3])],
                 [np.array([1e-3, 4e-3]), np.array([2e-3, 12e-3])],
                 [np.array([0, 2]), np.array([1, 3])])
    assert s.busy_share(10e-3) == pytest.approx(0.35)
    assert Schedule([np.zeros(0)], [np.zeros(0)], [np.zeros(0, int)]).busy_share(0.1) == 0.0
