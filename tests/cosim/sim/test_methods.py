"""What CoCMT's sender puts in its packets and what the ego fuses of them."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from cocmt.boxes import transform_boxes
from cocmt.config import ModelConfig
from cocmt.heads import boxes_to_codes
from cocmt.model import build_model
from cosim import wire
from cosim.core.config import CodecConfig
from cosim.sim.methods import CoCMTFusion, LateFusion, build_methods, without_own_box
from cosim.scene.perception import AgentPerception, FramePerception
from cosim.scene.world import pose_matrix, relative_pose


def agent(pose: np.ndarray, boxes: np.ndarray, width: int, seed: int) -> AgentPerception:
    rng = np.random.default_rng(seed)
    k = len(boxes)
    codes = boxes_to_codes(torch.from_numpy(boxes).float()).numpy()
    return AgentPerception(
        vehicle_id=f"v{seed}", pose=pose, position_m=pose[:3, 3].copy(),
        queries=rng.standard_normal((k, width)).astype(np.float32),
        centres=codes[:, :3].copy(), scores=np.linspace(0.9, 0.5, k).astype(np.float32),
        codes=codes, boxes=np.zeros((0, 7)), box_scores=np.zeros(0), points=100)


def test_a_cav_sends_its_refined_boxes_and_the_ego_fuses_from_them():
    model = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0), 0).eval()
    with torch.no_grad():
        for head in model.fusion.eqformer.heads:
            head.zero_residuals()          # the fused boxes are then the senders' own
    method = CoCMTFusion(model, CodecConfig(), layout="per_fragment", k_max=8, name="cocmt",
                         range_m=51.2)
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(104.0, 47.0, 1.9, 1.9)
    sent = np.array([[2.0, 1.0, -1.0, 4.4, 1.9, 1.6, 0.4],
                     [-3.0, 4.0, -1.0, 6.0, 2.4, 2.9, -2.5],
                     [5.0, -6.0, -1.0, 3.9, 1.7, 1.5, 3.0]])
    ego = agent(ego_pose, np.zeros((0, 7)), model.config.width, 0)
    cav = agent(cav_pose, sent, model.config.width, 1)

    offered = method.offer(cav, 1, 0, 0.0, 1e6, 0)
    (received,), rejected = wire.reassemble(offered.fragments, sender=1)
    assert rejected == 0 and offered.items == 3
    np.testing.assert_allclose(received.packet.boxes, sent, atol=1e-5)   # size and yaw travel

    frame = FramePerception(frame=0, time_s=0.0, agents=[ego, cav], agent_vehicles=np.zeros(2, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)))
    fused = method.fuse(frame, {1: [received]})
    want = transform_boxes(sent, relative_pose(cav_pose, ego_pose))
    got = fused.boxes[np.argsort(-fused.scores)]
    assert fused.items_fused == 3 and len(got) == 3
    np.testing.assert_allclose(got[:, :6], want[:, :6], atol=1e-3)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 6] - want[:, 6]))), 0.0, atol=1e-3)


@pytest.mark.parametrize("name", ["late", "cocmt"])
def test_the_ego_aligns_what_it_receives_with_the_reported_poses(name):
    model = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0), 0).eval()
    with torch.no_grad():
        for head in model.fusion.eqformer.heads:
            head.zero_residuals()
    method = (CoCMTFusion(model, CodecConfig(), layout="per_fragment", k_max=8, name="cocmt",
                          range_m=51.2) if name == "cocmt" else LateFusion(CodecConfig(), 51.2))
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(104.0, 47.0, 1.9, 1.9)
    # what GNSS/INS tells each: the CAV 0.8 m east and 3 deg off, the ego 0.4 m south
    cav_said, ego_said = pose_matrix(104.8, 47.0, 1.9, 1.9 + np.radians(3.0)), \
        pose_matrix(100.0, 49.6, 1.9, 0.3)
    sent = np.array([[12.0, 1.0, -1.0, 4.4, 1.9, 1.6, 0.4]])
    ego = replace(agent(ego_pose, np.zeros((0, 7)), model.config.width, 0), reported_pose=ego_said)
    cav = agent(cav_pose, sent, model.config.width, 1)
    cav = replace(cav, boxes=sent, box_scores=np.array([0.9]), reported_pose=cav_said)
    offered = method.offer(cav, 1, 0, 0.0, 1e6, 0)
    (received,), _ = wire.reassemble(offered.fragments, sender=1)
    np.testing.assert_allclose(received.packet.pose[:2, 3], cav_said[:2, 3], atol=1e-3)
    frame = FramePerception(frame=0, time_s=0.0, agents=[ego, cav], agent_vehicles=np.zeros(2, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)))
    fused = method.fuse(frame, {1: [received]})
    got = fused.boxes[np.argmax(fused.scores)]
    want = transform_boxes(sent, relative_pose(cav_said, ego_said))[0]
    truth = transform_boxes(sent, relative_pose(cav_pose, ego_pose))[0]
    np.testing.assert_allclose(got[:2], want[:2], atol=1e-3)
    assert np.hypot(*(got[:2] - truth[:2])) > 0.2      # not where the car is


def test_the_papers_message_carries_centres_only():
    model = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0), 0).eval()
    boxed = CoCMTFusion(model, CodecConfig(), layout="per_fragment", k_max=8, name="cocmt",
                         range_m=51.2)
    paper = CoCMTFusion(model, CodecConfig(query_boxes=False), layout="per_fragment", k_max=8,
                        name="cocmt", range_m=51.2)
    sent = np.array([[2.0, 1.0, -1.0, 4.4, 1.9, 1.6, 0.4], [-3.0, 4.0, -1.0, 6.0, 2.4, 2.9, -2.5]])
    cav = agent(pose_matrix(4.0, -3.0, 1.9, 1.6), sent, model.config.width, 1)
    a, b = boxed.offer(cav, 1, 0, 0.0, 1e6, 0), paper.offer(cav, 1, 0, 0.0, 1e6, 0)
    assert a.bits - b.bits == 2 * 16 * 8                    # 4 float32 per query fewer
    (got,), _ = wire.reassemble(b.fragments, sender=1)
    np.testing.assert_allclose(got.packet.boxes, sent[:, :3], atol=1e-5)


def test_the_ego_drops_a_cavs_box_of_itself_and_keeps_the_others():
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(112.0, 47.0, 1.9, 2.9)
    # world boxes: a car beside the ego, the ego's body (centred below its sensor), the CAV
    world = np.array([[100.0 - 3.5 * np.sin(0.3), 50.0 + 3.5 * np.cos(0.3), 0.75, 4.6, 1.8, 1.5, 0.3],
                      [100.0, 50.0, 0.75, 4.6, 1.8, 1.5, 0.3],
                      [112.0, 47.0, 0.75, 4.6, 1.8, 1.5, 2.9]])
    to_cav = np.linalg.inv(cav_pose)
    seen = transform_boxes(world[:2], to_cav) + np.array([0.2, -0.1, 0, 0.1, 0, 0, 0.02])  # its errors
    cav = AgentPerception(vehicle_id="v1", pose=cav_pose, position_m=cav_pose[:3, 3].copy(),
                          queries=np.zeros((0, 8), np.float32), centres=np.zeros((0, 3), np.float32),
                          scores=np.zeros(0, np.float32), codes=np.zeros((0, 8), np.float32),
                          boxes=seen, box_scores=np.array([0.9, 0.8]), points=100)
    ego = replace(cav, vehicle_id="v0", pose=ego_pose, position_m=ego_pose[:3, 3].copy(),
                  boxes=np.zeros((0, 7)), box_scores=np.zeros(0))
    frame = FramePerception(frame=0, time_s=0.0, agents=[ego, cav], agent_vehicles=np.array([1, 2]),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=world, building_boxes=np.zeros((0, 7)))
    np.testing.assert_allclose(frame.own_box[[0, 1, 3, 4, 5, 6]], [0, 0, 4.6, 1.8, 1.5, 0], atol=1e-9)
    late = LateFusion(CodecConfig(), range_m=51.2)
    (received,), _ = wire.reassemble(late.offer(cav, 1, 0, 0.0, 1e6, 0).fragments, sender=1)
    fused = late.fuse(frame, {1: [received]})
    assert sorted(fused.scores.round(3)) == [0.8, 0.9]          # the ego among the CAV's boxes
    report = without_own_box(fused, frame)
    assert report.scores.round(3).tolist() == [0.9] and report.items_fused == 2
    assert abs(report.boxes[0, 0]) < 0.5 and abs(report.boxes[0, 1] - 3.5) < 0.5   # the car beside


def test_merged_late_fusion_counts_the_ego_and_a_cav_seeing_one_car():
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(112.0, 47.0, 1.9, 2.9)
    car = np.array([[100.0 - 3.5 * np.sin(0.3), 50.0 + 3.5 * np.cos(0.3), 0.75, 4.6, 1.8, 1.5, 0.3]])
    seen = transform_boxes(car, np.linalg.inv(cav_pose)) + np.array([0.2, -0.1, 0, 0.1, 0, 0, 0.02])
    cav = AgentPerception(vehicle_id="v1", pose=cav_pose, position_m=cav_pose[:3, 3].copy(),
                          queries=np.zeros((0, 8), np.float32), centres=np.zeros((0, 3), np.float32),
                          scores=np.zeros(0, np.float32), codes=np.zeros((0, 8), np.float32),
                          boxes=seen, box_scores=np.array([0.8]), points=100)
    ego = replace(cav, vehicle_id="v0", pose=ego_pose, position_m=ego_pose[:3, 3].copy(),
                  boxes=transform_boxes(car, np.linalg.inv(ego_pose)), box_scores=np.array([0.6]))
    frame = FramePerception(frame=0, time_s=0.0, agents=[ego, cav], agent_vehicles=np.array([1, 2]),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=car, building_boxes=np.zeros((0, 7)))
    model = build_model(ModelConfig.tiny(), 0)
    late, merged = build_methods(("late", "late_merged"), model, CodecConfig(), k_max=8, range_m=51.2)
    (received,), _ = wire.reassemble(late.offer(cav, 1, 0, 0.0, 1e6, 0).fragments, sender=1)
    assert late.fuse(frame, {1: [received]}).scores == pytest.approx([0.8])       # the best view
    fused = merged.fuse(frame, {1: [received]})
    assert merged.name == "late_merged" and fused.scores == pytest.approx([1 - 0.2 * 0.4])
    assert abs(fused.boxes[0, 1] - 3.5) < 0.2                   # between the two views


def test_the_ego_refuses_more_cavs_than_its_model_fuses_instead_of_dropping_them():
    # A run checks agents.max_agents against the model at load (weights.check_fits), so
    # more messages than the model's L - 1 is a bug; the ego says so rather than drop
    # (and so stop counting) some of them.
    model = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0), 0).eval()
    assert model.config.max_agents == 3
    method = CoCMTFusion(model, CodecConfig(), layout="per_fragment", k_max=8, name="cocmt",
                         range_m=51.2)
    box = np.array([[2.0, 1.0, -1.0, 4.4, 1.9, 1.6, 0.4]])
    agents = [agent(pose_matrix(3.0 * i, 0.0, 1.9, 0.0), box, model.config.width, i) for i in range(4)]
    received = {slot: wire.reassemble(method.offer(agents[slot], slot, 0, 0.0, 1e6, 0).fragments,
                                      sender=slot)[0] for slot in (1, 2, 3)}
    frame = FramePerception(frame=0, time_s=0.0, agents=agents, agent_vehicles=np.zeros(4, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)))
    assert method.fuse(frame, {1: received[1], 2: received[2]}).items_fused == 2
    with pytest.raises(ValueError, match="1..3 messages"):
        method.fuse(frame, received)


def mixed_case(box_tail: str):
    """A CAV whose three top queries are three cars and whose detector also reported a
    fourth car no query covers; the budget carries one fp32 query beside four boxes."""
    model = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0), 0).eval()
    with torch.no_grad():
        for head in model.fusion.eqformer.heads:
            head.zero_residuals()
    cars = np.array([[2.0, 1.0, -1.0, 4.4, 1.9, 1.6, 0.4], [-3.0, 4.0, -1.0, 6.0, 2.4, 2.9, -2.5],
                     [5.0, -6.0, -1.0, 3.9, 1.7, 1.5, 3.0], [12.0, 9.0, -1.0, 4.5, 1.8, 1.5, 1.0]])
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(104.0, 47.0, 1.9, 1.9)
    cav = replace(agent(cav_pose, cars[:3], model.config.width, 1),
                  boxes=cars + 0.05, box_scores=np.array([0.9, 0.8, 0.7, 0.6]))
    ego = agent(ego_pose, np.zeros((0, 7)), model.config.width, 0)
    codec = CodecConfig(precisions=("fp32",), box_tail=box_tail)
    method = CoCMTFusion(model, codec, layout="per_fragment", k_max=8, name="cocmt", range_m=51.2)
    one_query = wire.encoded_bits(1, width=model.config.width)
    frame = FramePerception(frame=0, time_s=0.0, agents=[ego, cav], agent_vehicles=np.zeros(2, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)))
    return method, cav, frame, cars, cav_pose, ego_pose, one_query


@pytest.mark.parametrize("box_tail, boxes", [("uncovered", 3), ("all", 4)])
def test_a_mixed_message_sends_boxes_for_what_its_queries_leave_out(box_tail, boxes):
    method, cav, frame, cars, cav_pose, ego_pose, one_query = mixed_case(box_tail)
    budget = one_query + wire.encoded_bits(4, kind="box")      # not two queries and 3 boxes
    offered = method.offer(cav, 1, 0, 0.0, budget, 7)
    assert offered.bits <= budget and offered.items == 1 + boxes
    received, rejected = wire.reassemble(offered.fragments, sender=1)
    assert rejected == 0 and len(received) == 2                 # a query part, a box part
    query = next(r.packet for r in received if isinstance(r.packet, wire.QueryPacket))
    tail = next(r.packet for r in received if isinstance(r.packet, wire.BoxPacket))
    assert query.k == 1 and tail.k == boxes
    np.testing.assert_allclose(tail.boxes, (cars + 0.05)[4 - boxes:], atol=1e-5)
    fused = method.fuse(frame, {1: received})
    # the query's car once (the box beside it, within a metre, is dropped), the rest as boxes
    want = transform_boxes(cars, relative_pose(cav_pose, ego_pose))
    assert len(fused.boxes) == 4
    gap = np.linalg.norm(fused.boxes[:, None, :2] - want[None, :, :2], axis=2)
    assert (gap.min(axis=0) < 0.2).all()


def test_with_every_box_a_lost_query_part_still_reports_its_cars():
    method, cav, frame, cars, cav_pose, ego_pose, one_query = mixed_case("all")
    offered = method.offer(cav, 1, 0, 0.0, one_query + wire.encoded_bits(4, kind="box"), 7)
    boxes_only = [f for f in offered.fragments
                  if isinstance(wire.reassemble([f], sender=1)[0][0].packet, wire.BoxPacket)]
    received, _ = wire.reassemble(boxes_only, sender=1)
    fused = method.fuse(frame, {1: received})
    assert len(fused.boxes) == 4 and fused.items_fused == 4
    # and a budget below one box and the query sends the best-scored boxes alone
    small = method.offer(cav, 1, 0, 0.0, wire.encoded_bits(2, kind="box"), 7)
    (got,), _ = wire.reassemble(small.fragments, sender=1)
    assert isinstance(got.packet, wire.BoxPacket) and got.packet.scores.tolist() == \
        pytest.approx([0.9, 0.8])


def test_cocmt_compensated_fuses_with_its_own_fusion_and_each_message_age():
    model = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0), 0).eval()
    fuser = build_model(ModelConfig.tiny(cohead_residual=True, detection_threshold=0.0,
                                         mln_time=True), 0).eval()
    fuser.detector.load_state_dict(model.detector.state_dict())
    seen = []
    fuse = fuser.fuse
    fuser.fuse = lambda own, messages: seen.append([own.age_s] + [m.age_s for m in messages]) \
        or fuse(own, messages)
    with pytest.raises(ValueError, match="needs the compensated model"):
        build_methods(("cocmt_compensated",), model, CodecConfig(), k_max=8, range_m=51.2)
    plain, compensated = build_methods(("cocmt", "cocmt_compensated"), model, CodecConfig(),
                                       k_max=8, range_m=51.2, compensated=fuser)
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(104.0, 47.0, 1.9, 1.9)
    sent = np.array([[6.0, 1.0, -1.0, 4.4, 1.9, 1.6, 0.4]])
    ego = agent(ego_pose, np.zeros((0, 7)), model.config.width, 0)
    cav = agent(cav_pose, sent, model.config.width, 1)
    frame = FramePerception(frame=3, time_s=10.3, agents=[ego, cav], agent_vehicles=np.zeros(2, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)))
    # the sender captured 150 ms before the ego: its message's timestamp says so
    offered = compensated.offer(cav, 1, 3, 10.15, 1e6, 0)
    assert offered.fragments == plain.offer(cav, 1, 3, 10.15, 1e6, 0).fragments   # same bits
    (received,), _ = wire.reassemble(offered.fragments, sender=1)
    compensated.fuse(frame, {1: [received]})
    assert seen == [[0.0, pytest.approx(0.15)]]
    compensated.fuse(replace(frame, time_s=10.45), {1: [received]})   # a later fusion
    assert seen[1] == [0.0, pytest.approx(0.30)]
    plain.fuse(frame, {1: [received]})
    assert len(seen) == 2                                  # cocmt fuses with its own model


def test_cpm_sends_a_cpm_within_the_budget_and_the_ego_fuses_its_quantised_boxes():
    from cosim.sim.methods import CpmFusion
    from cosim.wire.cpm import CPM_HEADER_BYTES, decode_cpm

    method = CpmFusion(CodecConfig(), 51.2)
    ego_pose, cav_pose = pose_matrix(100.0, 50.0, 1.9, 0.3), pose_matrix(104.0, 47.0, 1.9, 1.9)
    rng = np.random.default_rng(4)
    sent = np.c_[rng.uniform(-30, 30, (60, 2)), np.full(60, -1.0), np.full(60, 4.4),
                 np.full(60, 1.9), np.full(60, 1.6), rng.uniform(-3, 3, 60)]
    cav = replace(agent(cav_pose, np.zeros((0, 7)), 8, 1), boxes=sent,
                  box_scores=np.linspace(0.95, 0.3, 60))
    small = method.offer(cav, 1, 0, 10.0, 8 * 800, 0)                # 800 B: one short CPM
    assert 0 < small.items < 60 and small.bits <= 8 * 800 and len(small.fragments) == 1
    full = method.offer(cav, 1, 0, 10.0, 1e6, 0)
    assert full.items == 60 and len(full.fragments) == 2             # 60 boxes: two segments
    cpm = decode_cpm(full.fragments[0][CPM_HEADER_BYTES:-8])
    assert cpm.segment == (1, 2) and cpm.time_s == pytest.approx(10.0)
    (received,), rejected = wire.reassemble(full.fragments[1:], sender=1)   # one segment lost
    assert rejected == 0 and received.k is None and len(received.indices) == 60 - len(cpm.scores)
    ego = agent(ego_pose, np.zeros((0, 7)), 8, 0)
    frame = FramePerception(frame=0, time_s=10.0, agents=[ego, cav], agent_vehicles=np.zeros(2, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)))
    fused = method.fuse(frame, {1: [received]})
    assert fused.items_fused == len(received.indices)
    # what arrived lands where the sender saw it, to the CPM's centimetres and 0.1 deg
    want = transform_boxes(sent[received.indices], relative_pose(cav_pose, ego_pose))
    near = np.linalg.norm(want[:, None, :2] - fused.boxes[None, :, :2], axis=2).min(axis=1)
    inside = (np.abs(want[:, :2]) <= 51.2).all(axis=1)
    assert inside.any() and (near[inside] < 0.1).all()
