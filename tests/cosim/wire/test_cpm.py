"""The CPM codec: the standard's quantisation, its limits, bad bytes, and the standard's ASN.1."""

import glob
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.core.errors import PacketError
from cosim.scene.world import pose_matrix
from cosim.wire.cpm import MAX_OBJECTS, decode_cpm, encode_cpm

POSE = pose_matrix(123.4, -56.7, 1.9, 0.7)


def boxes(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    b = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-1.5, -0.5, n), rng.uniform(3.5, 12, n),
              rng.uniform(1.6, 2.5, n), rng.uniform(1.4, 3.5, n), rng.uniform(-np.pi, np.pi, n)]
    return b, rng.uniform(0.05, 1.0, n)


def test_a_cpm_round_trips_with_the_standards_steps_rounded_up():
    sent, scores = boxes(20)
    cpm = decode_cpm(encode_cpm(17, 41.3, POSE, sent, scores))
    assert cpm.station_id == 17 and cpm.time_s == pytest.approx(41.3) and cpm.segment is None
    error = cpm.boxes - sent
    error[:, 6] = np.angle(np.exp(1j * error[:, 6]))
    # each value is the next step up: centimetres, decimetres, 0.1 deg, percent
    steps = np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1, np.radians(0.1)])
    assert (error >= -1e-9).all() and (error < steps + 1e-9).all()
    assert ((cpm.scores - scores >= -1e-9) & (cpm.scores - scores < 0.01 + 1e-9)).all()
    # the reference position: 0.1 micro-degree and 0.1 deg of heading
    np.testing.assert_allclose(cpm.pose[:3, 3], POSE[:3, 3], atol=0.02)
    turn = np.arctan2(cpm.pose[1, 0], cpm.pose[0, 0]) - 0.7
    assert abs(np.angle(np.exp(1j * turn))) <= np.radians(0.1)


def test_sizes_and_scores_outside_the_standards_ranges_are_clipped_to_them():
    sent = np.array([[0.0, 0.0, 0.0, 40.0, 0.01, 2.0, 0.0]])
    cpm = decode_cpm(encode_cpm(1, 0.0, POSE, sent, np.array([0.0])))
    assert cpm.boxes[0, 3] == pytest.approx(25.5) and cpm.boxes[0, 4] == pytest.approx(0.1)
    assert cpm.scores[0] == pytest.approx(0.01)          # ConfidenceLevel starts at 1 %


def test_at_most_255_objects_and_each_object_costs_bytes():
    sent, scores = boxes(MAX_OBJECTS + 1)
    with pytest.raises(ValueError, match="at most 255"):
        encode_cpm(1, 0.0, POSE, sent, scores)
    full = decode_cpm(encode_cpm(1, 0.0, POSE, sent[:MAX_OBJECTS], scores[:MAX_OBJECTS]))
    assert len(full.boxes) == MAX_OBJECTS
    sizes = [len(encode_cpm(1, 0.0, POSE, sent[:n], scores[:n])) for n in (0, 1, 2, 20)]
    assert sizes[0] < sizes[1] < sizes[2] < sizes[3]
    assert 20 <= sizes[2] - sizes[1] <= 30                # ~25 B a box with these fields


def test_a_segment_says_which_of_how_many_it_is():
    sent, scores = boxes(3)
    assert decode_cpm(encode_cpm(1, 0.0, POSE, sent, scores, segment=(2, 3))).segment == (2, 3)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_malformed_bytes_are_a_packet_error_never_a_crash(data):
    good = encode_cpm(5, 1.0, POSE, *boxes(4))
    kind = data.draw(st.sampled_from(["truncate", "flip", "random"]))
    if kind == "truncate":
        bad = good[:data.draw(st.integers(0, len(good) - 1))]
    elif kind == "flip":
        i = data.draw(st.integers(0, len(good) - 1))
        bad = good[:i] + bytes([good[i] ^ data.draw(st.integers(1, 255))]) + good[i + 1:]
    else:
        bad = data.draw(st.binary(min_size=0, max_size=200))
    try:
        cpm = decode_cpm(bad)
    except PacketError:
        return
    assert np.isfinite(cpm.boxes).all() and ((cpm.scores > 0) & (cpm.scores <= 1)).all()


STANDARD = os.environ.get("COSIM_ETSI_ASN1")   # a directory of the standard's .asn modules


@pytest.mark.skipif(not STANDARD, reason="COSIM_ETSI_ASN1 names no directory of the "
                    "standard's ASN.1 modules (TS 103 324 v2.1.1 with the CDD it imports)")
def test_the_same_cpm_encodes_to_the_same_bytes_with_the_standards_own_modules():
    import asn1tools

    from cosim.wire import cpm as module

    standard = asn1tools.compile_files(sorted(glob.glob(os.path.join(STANDARD, "*.asn"))), "uper")
    ours = module._spec()
    sent, scores = boxes(30, seed=3)
    message = encode_cpm(9, 12.5, POSE, sent, scores, segment=(1, 2))
    value = ours.decode("CollectivePerceptionMessage", message)
    assert standard.encode("CollectivePerceptionMessage", value) == message
    for container in value["payload"]["cpmContainers"]:
        name = {1: "OriginatingVehicleContainer", 3: "SensorInformationContainer",
                5: "PerceivedObjectContainer"}[container["containerId"]]
        inner = ours.decode(name, container["containerData"])
        assert standard.encode(name, inner) == container["containerData"]
        assert standard.decode(name, container["containerData"]) == inner


def test_a_cpm_too_large_for_a_packet_is_segmented_and_each_segment_reads_alone():
    from cosim.wire.cpm import MAX_SEGMENTS, segment_cpm

    sent, scores = boxes(120, seed=5)
    one = segment_cpm(3, 2.0, POSE, sent[:10], scores[:10], max_bytes=1398)
    assert len(one) == 1 and decode_cpm(one[0]).segment is None
    parts = segment_cpm(3, 2.0, POSE, sent, scores, max_bytes=1398)
    assert len(parts) == 3 and all(len(p) <= 1398 for p in parts)
    read = [decode_cpm(p) for p in parts]
    assert [c.segment for c in read] == [(1, 3), (2, 3), (3, 3)]
    got = np.concatenate([c.scores for c in read])
    assert len(got) == 120 and (np.diff(got) <= 0).all()          # best scores first
    # a segment holds as many objects as fit: one more would not
    first = len(read[0].scores)
    more = encode_cpm(3, 2.0, POSE, sent[:first + 1], scores[:first + 1], segment=(1, 3))
    assert len(more) > 1398
    # at most 8 segments: the lowest scores are what is left out
    many, many_scores = boxes(600, seed=6)
    capped = segment_cpm(3, 2.0, POSE, many, many_scores, max_bytes=1398)
    kept = np.concatenate([decode_cpm(p).scores for p in capped])
    assert len(capped) == MAX_SEGMENTS and len(kept) < 600
    assert kept.min() >= np.sort(many_scores)[::-1][len(kept) - 1] - 0.01
    with pytest.raises(ValueError, match="holds no CPM"):
        segment_cpm(3, 2.0, POSE, sent, scores, max_bytes=40)


def test_cpm_segments_on_the_wire_are_checked_and_kept_segment_by_segment():
    from cosim import wire
    from cosim.wire.cpm import cpm_bytes, cpm_packets, fit_cpm

    sent, scores = boxes(120, seed=7)
    packets = cpm_packets(4, 9, 3.5, POSE, sent, scores, message_id=77, mtu_bytes=1398)
    assert len(packets) == 3 and all(len(p) <= 1398 for p in packets)
    assert sum(map(len, packets)) == cpm_bytes(120, 1398)          # sizes ignore the values
    n, bits = fit_cpm(8 * cpm_bytes(50, 1398), 120, 1398)
    assert n == 50 and bits == 8 * cpm_bytes(50, 1398)
    assert fit_cpm(8 * 30, 120, 1398) == (0, 0)                   # not even an empty CPM
    (whole,), rejected = wire.reassemble(packets + packets[:1], sender=4)
    assert rejected == 0 and whole.k == 120 and whole.duplicates == 1
    order = np.argsort(-scores, kind="stable")
    np.testing.assert_array_equal(whole.indices, np.arange(120))
    np.testing.assert_allclose(whole.packet.boxes[:, :2], sent[order, :2], atol=0.011)
    expect = wire.Expected(frame=9, time_s=3.5)
    bad = [p[:-1] + bytes([p[-1] ^ 1]) for p in packets[:1]]                      # check value
    other = cpm_packets(4, 9, 3.6, POSE, sent, scores, message_id=77, mtu_bytes=1398)[1:2]
    late = cpm_packets(4, 10, 3.5, POSE, sent, scores, message_id=78, mtu_bytes=1398)[:1]
    for packet, fragment in ((bad[0], "checksum"), (packets[0][:20], "truncated"),
                             (late[0], "frame 10")):
        r = wire.Reassembler(expect=expect)
        with pytest.raises(PacketError, match=fragment):
            r.add(packet, sender=4)
    r = wire.Reassembler()
    r.add(packets[0], sender=4)
    with pytest.raises(PacketError, match="contradicts its other segments"):
        r.add(other[0], sender=4)                          # another time, same message id


def test_the_sensor_container_states_the_lidars_range_and_field_of_view():
    from cosim.wire import cpm as module

    message = encode_cpm(2, 0.0, POSE, *boxes(1), sensor_range_m=80.0,
                         vertical_fov_deg=(-25.0, 15.0))
    value = module._spec().decode("CollectivePerceptionMessage", message)
    data = {c["containerId"]: c["containerData"] for c in value["payload"]["cpmContainers"]}
    (sensor,) = module._spec().decode("SensorInformationContainer", data[3])
    kind, region = sensor["perceptionRegionShape"]
    assert sensor["sensorType"] == 2 and kind == "radial"              # lidar
    assert region["range"] == 800                                     # 0.1 m steps
    assert (region["horizontalOpeningAngleStart"], region["horizontalOpeningAngleEnd"]) == (0, 3599)
    # elevations as angles in [0, 360): -25 deg is 335.0 deg
    assert (region["verticalOpeningAngleStart"], region["verticalOpeningAngleEnd"]) == (3350, 150)
