"""Message ids: what keeps the fragments of a sender's messages apart at the ego.

The wire tells messages apart by (sender, message id) and does not make ids unique:
the fragments of two messages of one sender that share the id, frame, timestamp and
pose would mix into one. The simulator numbers a sender's messages by transport frame
and builds one reassembler per transport frame; these tests hold both halves.
"""

import numpy as np

from cosim import wire
from cosim.link.transport import transport_frame
from cosim.scene.world import pose_matrix
from cosim.sim.exchange import message_id


def test_a_senders_ids_never_repeat_in_a_run():
    methods, frames = 5, 4000
    ids = [message_id(transport_frame(f, m, methods)) for f in range(frames)
           for m in range(methods)]
    assert len(set(ids)) == len(ids)
    # a compact fragment carries 16 bits: they repeat only 65,536 transport frames apart
    compact = [i & 0xFFFF for i in ids]
    assert len(set(compact)) == len(compact)
    assert message_id(transport_frame(65_536, 1, 5)) & 0xFFFF == message_id(1)


def test_the_methods_of_one_frame_stay_apart_even_in_one_reassembler():
    # the case that mixes when ids repeat: the same sender, frame, timestamp and pose
    rng = np.random.default_rng(0)
    pose = pose_matrix(10.0, 5.0, 1.9, 0.3)

    def message(seed: int) -> wire.QueryPacket:
        r = np.random.default_rng(seed)
        return wire.QueryPacket(1, 42, 4.2, pose, r.standard_normal((3, 16)).astype(np.float32),
                                np.c_[r.uniform(-20, 20, (3, 3)), np.full((3, 3), 2.0),
                                      np.zeros(3)].astype(np.float32),
                                np.array([0.9, 0.5, 0.1], np.float32))

    packets = []
    for method in range(3):
        packets += wire.fragment(message(method), mtu_bytes=200,
                                 message_id=message_id(transport_frame(42, method, 3)))
    rng.shuffle(packets)
    got, rejected = wire.reassemble(packets, sender=1)
    assert rejected == 0 and len(got) == 3 and all(m.complete for m in got)
    for m, method in zip(sorted(got, key=lambda m: m.message_id), range(3)):
        np.testing.assert_array_equal(m.packet.queries, message(method).queries)
