"""The senders' queues across frames: flushed, or carried ahead of the next message."""

import numpy as np

from cosim.link.backlog import Backlog
from cosim.link.channel import Channel, Fate, NoLoss, Offer
from cosim.link.medium import Medium


def test_drop_stale_sends_each_message_alone():
    backlog = Backlog("drop_stale", limit=2, frame_s=0.1)
    queue = backlog.admit(7, np.full(5, 8000.0))
    assert len(queue.carried_bits) == 0 and queue.admitted == 5 and queue.dropped == 0
    backlog.keep({7: (np.full(5, 8000.0), np.array([0.0, 0.05, 0.1, 0.2, 0.3]))})
    assert backlog.held(7) == 0


def test_carry_sends_what_missed_the_air_first_and_drops_the_tail_when_full():
    backlog = Backlog("carry", limit=4, frame_s=0.1)
    bits = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    backlog.keep({7: (bits, np.array([0.0, 0.05, 0.1, 0.2, 0.3])),    # three had not started
                  8: (bits[:2], np.array([0.0, 0.01]))})              # all of it went out
    assert backlog.held(7) == 3 and backlog.held(8) == 0
    queue = backlog.admit(7, np.array([10.0, 20.0, 30.0]))
    np.testing.assert_array_equal(queue.carried_bits, [3.0, 4.0, 5.0])
    assert queue.admitted == 1 and queue.dropped == 2                  # room for one more
    np.testing.assert_array_equal(queue.bits(np.array([10.0, 20.0, 30.0])), [3, 4, 5, 10])
    assert backlog.admit(7, np.array([1.0])).admitted == 1             # taken: now empty
    backlog.keep({9: (bits, np.full(5, 0.2))})                          # 7 and 8 left the air
    assert backlog.held(7) == 0 and backlog.held(9) == 5


def test_a_carried_queue_holds_the_next_frame_air_and_its_message_keeps_its_own_fates():
    """Two frames of one sender on a 3 Mbps medium with 60 fragments of 1,398 B each
    (about 4 ms of air apiece, 0.24 s in all): with carry the second frame opens with the
    first frame's ~35 unsent fragments, so its own message ends later than alone."""
    channel = Channel(seed=1, medium=Medium(rate_bps=3e6), loss=NoLoss(), deadline_s=0.1)
    bits = np.full(60, 1398 * 8.0)

    def frame(backlog, f):
        queue = backlog.admit(5, bits)
        offer = Offer(sender=5, position_m=np.zeros(3), fragment_bits=queue.bits(bits))
        out = channel.transmit(frame=f, capture_s=0.1 * f, receiver=1,
                               receiver_position_m=np.array([20.0, 0, 0]), offers=[offer])
        o = out.outcomes[0]
        backlog.keep({5: (offer.fragment_bits, o.start_s)})
        return o.after(len(queue.carried_bits), queue.dropped), queue, out.cbr

    drop, carry = Backlog("drop_stale", frame_s=0.1), Backlog("carry", limit=80, frame_s=0.1)
    first_drop, _, _ = frame(drop, 0)
    first_carry, _, _ = frame(carry, 0)
    np.testing.assert_array_equal(first_drop.fate, first_carry.fate)     # nothing queued yet
    held = carry.held(5)
    assert 20 < held < 60 and held == int((first_carry.start_s >= 0.1).sum())
    again, queue_drop, _ = frame(drop, 1)
    late, queue_carry, _ = frame(carry, 1)
    assert len(queue_drop.carried_bits) == 0 and len(queue_carry.carried_bits) == held
    assert queue_carry.admitted == 80 - held and queue_carry.dropped == 60 - (80 - held)
    assert len(late.fate) == 60                                          # one fate per fragment
    assert (late.fate[queue_carry.admitted:] == Fate.LOST).all()         # the dropped tail
    assert (late.fate == Fate.DELIVERED).sum() < (again.fate == Fate.DELIVERED).sum()
    assert np.nanmin(late.start_s) > np.nanmin(again.start_s)
