from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cocmt.config import ModelConfig
from cocmt.boxes import relative_pose
from cocmt.fusion import build_fusion
from cocmt.message import QueryMessage

CFG = ModelConfig.tiny()  # L = 3 agents, N = 8 slots
D = CFG.width


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 1.8], [0, 0, 0, 1]])


def message(k: int, p: np.ndarray, seed: int, agent: int = 0) -> QueryMessage:
    g = torch.Generator().manual_seed(seed)
    return QueryMessage(queries=torch.randn(k, D, generator=g), centres=torch.randn(k, 3, generator=g) * 4,
                        scores=torch.rand(k, generator=g).sort(descending=True).values, pose=p,
                        agent_id=agent, frame=0)


@settings(max_examples=12, deadline=None)
@given(st.lists(st.integers(0, CFG.fusion_queries), min_size=1, max_size=CFG.max_agents))
def test_any_agent_count_and_partial_messages(ks):
    fusion = build_fusion(CFG, 0).eval()
    frame = [message(k, pose(5.0 * i, -3.0 * i, 0.4 * i), seed=i, agent=i) for i, k in enumerate(ks)]
    with torch.no_grad():
        out = fusion([frame])
    s = max(1, sum(ks))  # the messages end to end: no padding within a frame
    assert out.layer_codes.shape == (CFG.eqformer_layers, 1, s, 8) and out.valid.shape == (1, s)
    assert int(out.valid.sum()) == sum(ks)
    assert torch.isfinite(out.layer_codes).all()
    assert (out.scores[0][~out.valid[0]] == 0).all()


def test_empty_message_is_the_same_as_no_message():
    fusion = build_fusion(CFG, 0).eval()
    ego, cav = message(5, pose(0, 0, 0), 0), message(3, pose(10, 2, 0.5), 1, agent=1)
    empty = message(0, pose(-4, 4, 1.0), 2, agent=2)
    with torch.no_grad():
        a, b = fusion([[ego, cav]]), fusion([[ego, cav, empty]])
    assert torch.equal(a.valid.sum(), b.valid.sum())
    torch.testing.assert_close(a.layer_codes[:, a.valid], b.layer_codes[:, b.valid])


def test_trimmed_padding_gives_the_same_real_outputs_as_full_padding():
    trimmed, full = build_fusion(CFG, 0).eval(), build_fusion(CFG, 0).eval()
    full.trim_padding = False
    frame = [message(3, pose(0, 0, 0), 0), message(5, pose(6, 1, 0.3), 1, agent=1)]
    with torch.no_grad():
        a, b = trimmed([frame]), full([frame])
    assert b.valid.shape == (1, CFG.max_agents * CFG.fusion_queries) and a.valid.shape == (1, 3 + 5)
    torch.testing.assert_close(a.layer_codes[:, a.valid], b.layer_codes[:, b.valid])
    torch.testing.assert_close(a.scores[a.valid], b.scores[b.valid])


def test_without_validity_mask_the_sequence_is_always_full():
    fusion = build_fusion(ModelConfig.tiny(use_validity_mask=False), 0).eval()
    with torch.no_grad():
        out = fusion([[message(2, pose(0, 0, 0), 0)]])
    assert out.valid.shape == (1, CFG.max_agents * CFG.fusion_queries) and int(out.valid.sum()) == 2


def test_centres_are_moved_into_the_ego_frame():
    fusion = build_fusion(CFG, 0)
    ego_pose, cav_pose = pose(100.0, 50.0, 0.3), pose(110.0, 40.0, 1.2)
    ego, cav = message(2, ego_pose, 0), message(4, cav_pose, 1, agent=1)
    batch = fusion.pack([[ego, cav]])
    t = relative_pose(cav_pose, ego_pose)
    expected = cav.centres.double().numpy() @ t[:3, :3].T + t[:3, 3]
    assert batch.agent[0].tolist() == [0, 0, 1, 1, 1, 1]
    np.testing.assert_allclose(batch.centres[0, 2:].numpy(), expected, atol=1e-4)
    torch.testing.assert_close(batch.centres[0, :2], ego.centres)  # the ego's own unchanged
    # a world point seen by both agents lands on the same ego-frame position
    world = np.array([105.0, 45.0, 1.0, 1.0])
    seen_by_cav = np.linalg.inv(cav_pose) @ world
    seen_by_ego = np.linalg.inv(ego_pose) @ world
    np.testing.assert_allclose((t @ seen_by_cav)[:3], seen_by_ego[:3], atol=1e-9)


def test_too_many_agents_or_queries_rejected():
    fusion = build_fusion(CFG, 0)
    with pytest.raises(ValueError):
        fusion([[message(1, pose(0, 0, 0), i) for i in range(CFG.max_agents + 1)]])
    with pytest.raises(ValueError):
        fusion([[message(CFG.fusion_queries + 1, pose(0, 0, 0), 0)]])
    with pytest.raises(ValueError):
        fusion([[]])
    with pytest.raises(ValueError):
        fusion([])


def test_batched_frames_and_gradient_reaches_messages():
    fusion = build_fusion(CFG, 0).train()
    cav = message(4, pose(10, 0, 0.2), 1, agent=1)
    cav.queries.requires_grad_(True)
    out = fusion([[message(6, pose(0, 0, 0), 0), cav], [message(2, pose(0, 0, 0), 3)]])
    assert out.layer_codes.shape[1] == 2
    (out.layer_codes.sum() + out.layer_logits.sum()).backward()
    assert cav.queries.grad is not None and cav.queries.grad.abs().sum() > 0
    assert fusion.mln.gamma.weight.grad.abs().sum() > 0


@settings(max_examples=8, deadline=None)
@given(st.permutations([1, 2]), st.integers(0, 1000))
def test_reordering_cavs_only_permutes_fused_outputs(order, seed):
    fusion = build_fusion(CFG, 0).eval()
    torch.nn.init.normal_(fusion.mln.gamma.weight, std=0.05, generator=torch.Generator().manual_seed(seed))
    ks = [6, 4, 5]
    frame = [message(k, pose(4.0 * i, 2.0 - i, 0.3 * i), seed=seed + i, agent=i) for i, k in enumerate(ks)]
    with torch.no_grad():
        a = fusion([frame])
        b = fusion([[frame[0]] + [frame[i] for i in order]])
    start = [0, 6, 10]  # each message's first slot: the messages lie end to end
    rows = torch.cat([torch.arange(start[i], start[i] + ks[i]) for i in [0, *order]])
    torch.testing.assert_close(b.layer_codes, a.layer_codes[:, :, rows], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(b.valid, a.valid[:, rows])


def test_residual_coheads_start_from_each_senders_box_and_score():
    from cocmt.boxes import transform_boxes
    from cocmt.heads import boxes_to_codes, codes_to_boxes

    cfg = ModelConfig.tiny(cohead_residual=True)
    fusion = build_fusion(cfg, 0).eval()
    ego_pose, cav_pose = pose(100.0, 50.0, 0.3), pose(104.0, 47.0, 1.9)
    g = torch.Generator().manual_seed(5)
    own_boxes = torch.cat([torch.rand(3, 3, generator=g) * 4, torch.rand(3, 3, generator=g) + 1,
                           torch.rand(3, 1, generator=g) * 6 - 3], -1)
    own_boxes[:, 2] = -1.0  # inside the height range, which clamps the reference
    ego = message(3, ego_pose, 0)
    ego = QueryMessage(ego.queries, own_boxes[:, :3], ego.scores, ego_pose, 0, 0,
                       codes=boxes_to_codes(own_boxes))
    cav = message(4, cav_pose, 1, agent=1)
    cav_centres = torch.rand(4, 3, generator=g) * 3
    cav_centres[:, 2] = -1.0
    cav = QueryMessage(cav.queries, cav_centres, cav.scores, cav_pose, 1, 0)
    with torch.no_grad():
        out = fusion([[ego, cav]])
        sent, _ = fusion.prior(cav.queries[None], torch.rand(1, 4, 3))   # the sender's reading
    boxes = codes_to_boxes(out.layer_codes[:, 0]).double().numpy()       # (layers, 3 + 4, 7)
    cav_boxes = codes_to_boxes(sent[0]).double().numpy()
    cav_boxes[:, :3] = cav.centres.numpy()
    want = np.concatenate([own_boxes.double().numpy(),
                           transform_boxes(cav_boxes, relative_pose(cav_pose, ego_pose))])
    for layer in boxes:
        np.testing.assert_allclose(layer[:3], want[:3], atol=1e-4)
        np.testing.assert_allclose(layer[3:, :6], want[3:, :6], atol=1e-4)
        yaw_error = np.angle(np.exp(1j * (layer[3:, 6] - want[3:, 6])))
        np.testing.assert_allclose(yaw_error, 0.0, atol=1e-4)
    torch.testing.assert_close(out.scores[0, out.valid[0]], torch.cat([ego.scores, cav.scores]))


def test_residual_coheads_start_from_the_box_a_cav_sent():
    from cocmt.boxes import transform_boxes
    from cocmt.heads import boxes_to_codes, codes_to_boxes

    fusion = build_fusion(ModelConfig.tiny(cohead_residual=True), 0).eval()
    ego_pose, cav_pose = pose(100.0, 50.0, 0.3), pose(104.0, 47.0, 1.9)
    g = torch.Generator().manual_seed(6)
    sent = torch.cat([torch.rand(4, 2, generator=g) * 3, torch.full((4, 1), -1.0),
                      torch.rand(4, 3, generator=g) * 3 + 1, torch.rand(4, 1, generator=g) * 6 - 3], -1)
    cav = message(4, cav_pose, 1, agent=1)
    cav = QueryMessage(cav.queries, sent[:, :3], cav.scores, cav_pose, 1, 0, codes=boxes_to_codes(sent))
    with torch.no_grad():
        out = fusion([[message(2, ego_pose, 0), cav]])
    got = codes_to_boxes(out.layer_codes[:, 0, 2:6]).double().numpy()   # (layers, 4, 7): after the ego's 2
    want = transform_boxes(sent.double().numpy(), relative_pose(cav_pose, ego_pose))
    for layer in got:     # the sender's own sizes and yaw, not the prior head's reading
        np.testing.assert_allclose(layer[:, :6], want[:, :6], atol=1e-4)
        np.testing.assert_allclose(np.angle(np.exp(1j * (layer[:, 6] - want[:, 6]))), 0.0, atol=1e-4)


def test_a_query_sent_from_outside_the_range_scores_zero():
    fusion = build_fusion(CFG, 0).eval()
    ego_pose, cav_pose = pose(0.0, 0.0, 0.0), pose(CFG.range_xy_m + 5.0, 0.0, 0.0)
    cav = message(3, cav_pose, 1, agent=1)
    centres = torch.tensor([[-8.0, 0.0, -1.0], [2.0, 0.0, -1.0], [-10.0, 1.0, -1.0]])  # 2nd: outside
    cav = QueryMessage(cav.queries, centres, cav.scores, cav_pose, 1, 0)
    with torch.no_grad():
        out = fusion([[message(2, ego_pose, 0), cav]])
    n = out.valid.shape[1] // 2
    scores = out.scores[0, n:n + 3]
    assert scores[1] == 0 and (scores[[0, 2]] > 0).all()


# ---------------------------------------------------------------- absurd but finite senders

CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "cocmt-cpu.pt"
HUGE = 1e30   # finite in float32 and float64, far beyond anything a sensor reports


def boxed_message(queries: np.ndarray, boxes: np.ndarray, scores: np.ndarray, p: np.ndarray,
                  agent: int) -> QueryMessage:
    from cocmt.heads import boxes_to_codes

    b = torch.tensor(boxes, dtype=torch.float32)
    return QueryMessage(torch.tensor(queries, dtype=torch.float32), b[:, :3].contiguous(),
                        torch.tensor(scores, dtype=torch.float32), p, agent_id=agent, frame=0,
                        codes=boxes_to_codes(b))


def absurd_cav(width: int, k: int, fields: set[str]) -> QueryMessage:
    """A CAV whose ``fields`` are extreme (the rest plausible); its boxes stand 20+ m from
    every ego box, beyond the proximity mask, so a plausible field changes nothing."""
    queries = np.full((k, width), HUGE if "features" in fields else 0.1)
    boxes = np.tile([45.0, 45.0, -1.0, 4.5, 1.8, 1.6, 0.3], (k, 1))
    if "centres" in fields:
        boxes[:, :3] = HUGE
    if "sizes" in fields:
        boxes[:, 3:6] = HUGE
    p = pose(HUGE, -HUGE, 0.7) if "pose" in fields else np.eye(4)
    return boxed_message(queries, boxes, np.ones(k), p, agent=1)


def ego_message(width: int, n: int) -> QueryMessage:
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-20, 20, (n, 2)), np.full(n, -1.0), np.full(n, 4.5),
                             np.full(n, 1.8), np.full(n, 1.6), rng.uniform(-3, 3, n)])
    return boxed_message(rng.standard_normal((n, width)), boxes, np.linspace(0.95, 0.5, n),
                         np.eye(4), agent=0)


@pytest.mark.parametrize("fields", [{"features", "centres", "sizes", "pose"}, {"features"},
                                    {"centres"}, {"sizes"}, {"pose"}], ids=sorted)
def test_a_cav_with_absurd_values_leaves_the_shipped_models_ego_detections(fields):
    from cocmt.checkpoint import load_checkpoint

    model = load_checkpoint(CHECKPOINT).model.eval()
    ego = ego_message(model.config.width, 20)
    bad = absurd_cav(model.config.width, 5, fields)
    with torch.no_grad():
        alone_boxes, alone_scores = model.boxes(model.fuse(ego, []))
        fused = model.fuse(ego, [bad])
        boxes, scores = model.boxes(fused)
    assert torch.isfinite(fused.scores).all() and torch.isfinite(fused.layer_codes[:, fused.valid]).all()
    assert len(alone_scores) > 10
    # Every box of the ego's own is still there, unchanged; anything else is the CAV's.
    for box, score in zip(alone_boxes, alone_scores):
        i = np.argmin(np.linalg.norm(boxes[:, :2] - box[:2], axis=1))
        np.testing.assert_allclose(boxes[i], box, atol=1e-4)
        assert scores[i] == pytest.approx(score, abs=1e-5)
    assert len(alone_scores) <= len(scores) <= len(alone_scores) + bad.k


def test_slots_that_overflow_are_dropped_before_attention_and_the_rest_is_unchanged():
    fusion = build_fusion(ModelConfig.tiny(cohead_residual=True), 0).eval()
    ego = ego_message(CFG.width, 6)
    with torch.no_grad():
        alone = fusion([[ego]])
        out = fusion([[ego, absurd_cav(CFG.width, 4, {"features"})]])
    assert out.valid.shape == (1, 6 + 4)
    assert out.valid[0, :6].all() and not out.valid[0, 6:].any()   # the CAV's slots: padding
    assert torch.isfinite(out.layer_codes).all() and torch.isfinite(out.scores).all()
    assert (out.scores[0, 6:] == 0).all()
    torch.testing.assert_close(out.layer_codes[:, 0, :6], alone.layer_codes[:, 0, :6])
    torch.testing.assert_close(out.scores[0, :6], alone.scores[0, :6])


def test_mln_aligns_the_cavs_queries_and_leaves_the_egos_as_sent():
    fusion = build_fusion(CFG, 0).eval()
    frame = [message(4, pose(0, 0, 0), 0), message(3, pose(6, 1, 0.3), 1, agent=1)]
    with torch.no_grad():
        before = fusion([frame])
        fusion.mln.gamma.bias.mul_(-2.0)     # another alignment of the CAV's queries
        after = fusion([frame])
        alone = fusion([frame[:1]])
    n = before.valid.shape[1] // 2
    assert not torch.allclose(before.layer_codes[:, 0, n:n + 3], after.layer_codes[:, 0, n:n + 3])
    # The ego's own queries skip MLN: alone, what it fuses does not depend on MLN's weights.
    fresh = build_fusion(CFG, 0).eval()
    with torch.no_grad():
        torch.testing.assert_close(fresh([frame[:1]]).layer_codes, alone.layer_codes)


def test_each_message_age_reaches_its_agents_alignment_and_the_ego_stays_at_zero():
    from dataclasses import replace

    cfg = ModelConfig.tiny(max_agents=3, fusion_queries=8, mln_time=True)
    fusion = build_fusion(cfg, 0).eval()
    torch.nn.init.normal_(fusion.mln.time.weight, std=0.5, generator=torch.Generator().manual_seed(2))
    torch.nn.init.normal_(fusion.mln.gamma.weight, std=0.5, generator=torch.Generator().manual_seed(3))
    ego, cav = message(5, pose(0, 0, 0), 1), message(5, pose(6, 1, 0.3), 2, agent=1)
    batch = fusion.pack([[replace(ego, age_s=9.0), replace(cav, age_s=0.15)]])
    assert batch.ages.tolist() == [[0.0, pytest.approx(0.15)]]          # the ego's own is 0
    with torch.no_grad():
        fresh = fusion([[ego, cav]])
        stale = fusion([[ego, replace(cav, age_s=0.15)]])
    assert not torch.allclose(stale.layer_codes, fresh.layer_codes)


def test_without_eqformer_attention_a_cav_changes_none_of_the_egos_slots():
    import dataclasses

    cfg = dataclasses.replace(CFG, score_threshold=0.0, proximity_m=1e3)   # masks let all meet
    ego, cav = message(5, pose(0, 0, 0), 0), message(4, pose(3, 1, 0.2), 1, agent=1)
    for attention in (True, False):
        fusion = build_fusion(dataclasses.replace(cfg, eqformer_attention=attention), 0).eval()
        with torch.no_grad():
            alone, with_cav = fusion([[ego]]), fusion([[ego, cav]])
        same = torch.allclose(alone.layer_codes[:, 0, :5], with_cav.layer_codes[:, 0, :5], atol=1e-6)
        assert same == (not attention)


def extended(cfg: ModelConfig, prefix: str, **setting):
    """(a fusion of ``cfg``, the same with ``setting``), the second loaded from the first's
    weights: what ``setting`` adds is exactly the parameters under ``prefix``."""
    import dataclasses

    plain = build_fusion(cfg, 0).eval()
    more = build_fusion(dataclasses.replace(cfg, **setting), 0).eval()
    missing, _ = more.load_state_dict(plain.state_dict(), strict=False)
    assert missing and all(k.startswith(prefix) for k in missing)
    return plain, more


def test_the_box_embedding_starts_at_nothing_and_then_lets_slots_read_each_others_sent_boxes():
    import dataclasses

    from cocmt.heads import boxes_to_codes

    cfg = dataclasses.replace(ModelConfig.tiny(cohead_residual=True), score_threshold=0.0, proximity_m=1e3)
    with pytest.raises(ValueError, match="box_embedding needs cohead_residual"):
        ModelConfig.tiny(box_embedding=True)
    plain, boxed = extended(cfg, "box_embed.", box_embedding=True)
    g = torch.Generator().manual_seed(7)
    ego_pose, cav_pose = pose(0.0, 0.0, 0.0), pose(4.0, 2.0, 0.5)
    ego = message(3, ego_pose, 0)

    def cav_sending(length: float) -> QueryMessage:
        sent = torch.tensor([[1.0, 0.5, -1.0, length, 1.8, 1.5, 0.2]] * 2)
        m = message(2, cav_pose, 1, agent=1)
        return QueryMessage(m.queries, sent[:, :3], m.scores, cav_pose, 1, 0, codes=boxes_to_codes(sent))

    with torch.no_grad():
        a, b = plain([[ego, cav_sending(4.5)]]), boxed([[ego, cav_sending(4.5)]])
        torch.testing.assert_close(a.layer_codes, b.layer_codes)    # the zero last layer adds nothing
        torch.testing.assert_close(a.layer_logits, b.layer_logits)
        # trained (any non-zero last layer), the ego's slots read the length the CAV sent
        boxed.box_embed[-1].weight.copy_(torch.randn(boxed.box_embed[-1].weight.shape, generator=g) * 0.1)
        for fusion in (plain, boxed):   # co-heads that read their features (zero residuals do not)
            for head in fusion.eqformer.heads:
                head.cls[-1].weight.copy_(torch.randn(head.cls[-1].weight.shape, generator=g))
        short, long = boxed([[ego, cav_sending(3.0)]]), boxed([[ego, cav_sending(6.0)]])
        unseen = plain([[ego, cav_sending(3.0)]]), plain([[ego, cav_sending(6.0)]])
    assert not torch.allclose(short.layer_logits[:, 0, :3], long.layer_logits[:, 0, :3])
    torch.testing.assert_close(unseen[0].layer_logits[:, 0, :3], unseen[1].layer_logits[:, 0, :3])


def test_the_quality_head_reads_the_fusion_rescores_it_and_moves_no_box():
    import dataclasses

    from cocmt.heads import codes_to_boxes
    from cocmt.losses import quality_loss

    cfg = dataclasses.replace(ModelConfig.tiny(cohead_residual=True), score_threshold=0.0)
    plain, rated = extended(cfg, "quality.", quality_head=True)
    frame = [message(4, pose(0.0, 0.0, 0.0), 0), message(3, pose(4.0, 2.0, 0.5), 1, agent=1)]
    a, b = plain([frame]), rated([frame])
    assert a.quality is None
    torch.testing.assert_close(a.layer_codes, b.layer_codes)     # the head moves no box
    torch.testing.assert_close(a.layer_logits, b.layer_logits)
    assert b.quality.shape == b.scores.shape and ((b.quality > 0) & (b.quality < 1)).all()
    torch.testing.assert_close(b.scores, (a.scores * b.quality).sqrt())   # IoU-aware scores
    # its loss reaches the head and the EQFormer's features, never a co-head
    target = codes_to_boxes(b.layer_codes[-1, 0, :2].detach())
    loss = quality_loss(b.quality_logits, b.layer_codes[-1], [target], b.valid)
    loss.backward()
    grads = {name: p.grad for name, p in rated.named_parameters()}
    assert all(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith("quality."))
    assert all(grads[n].abs().sum() > 0 for n in grads if n.startswith("eqformer.layers.0."))
    assert all(g is None for n, g in grads.items() if n.startswith("eqformer.heads."))


def test_view_merging_hands_the_last_co_head_a_weighted_mean_of_the_views_sent_boxes():
    import dataclasses
    import math

    from cocmt.heads import boxes_to_codes, codes_to_boxes

    cfg = dataclasses.replace(ModelConfig.tiny(cohead_residual=True), score_threshold=0.0, proximity_m=1e3)
    with pytest.raises(ValueError, match="view_merge needs cohead_residual"):
        ModelConfig.tiny(view_merge=True)
    plain, merging = extended(cfg, "merge.", view_merge=True)
    ego_pose, cav_pose = pose(0.0, 0.0, 0.0), pose(4.0, 2.0, 0.5)

    def sending(p: np.ndarray, boxes: list[list[float]], seed: int, agent: int) -> QueryMessage:
        sent = torch.tensor(boxes)
        m = message(len(boxes), p, seed, agent=agent)
        return QueryMessage(m.queries, sent[:, :3], m.scores, p, agent, 0, codes=boxes_to_codes(sent))

    # one car at ego (10, 0) seen by both, 0.6 m apart; a second car only the ego sees
    car_in_cav = (relative_pose(ego_pose, cav_pose)[:3] @ np.array([10.6, 0.0, 0.0, 1.0])).tolist()
    ego = sending(ego_pose, [[10.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0], [-20.0, 5.0, 0.0, 4.5, 1.8, 1.5, 1.0]], 0, 0)
    cav = sending(cav_pose, [[*car_in_cav, 4.5, 1.8, 1.5, -0.5]], 1, 1)
    with torch.no_grad():
        a, b = plain([[ego, cav]]), merging([[ego, cav]])
    torch.testing.assert_close(a.layer_codes[:-1], b.layer_codes[:-1])   # the layers before the last
    last, sent = codes_to_boxes(b.layer_codes[-1, 0]), codes_to_boxes(a.layer_codes[-1, 0])
    own = math.e / (math.e + 1.0)   # the start: its own box weighs e against e^0
    assert abs(float(last[0, 0]) - (10.0 * own + 10.6 * (1 - own))) < 1e-3
    assert abs(float(last[2, 0]) - (10.6 * own + 10.0 * (1 - own))) < 1e-3
    torch.testing.assert_close(last[1], sent[1])   # no other view within 2 m: its own box


# ---------------------------------------------------------------- scores blended with the senders'

def test_blended_scores_are_the_weighted_geometric_mean_of_fused_and_sent():
    from cocmt.fusion import blend_sent_scores

    fused = torch.tensor([0.81, 0.25, 0.0, 1.0, 0.04])
    sent = torch.tensor([0.01, 1.0, 0.9, 0.36, 0.0])
    assert blend_sent_scores(fused, sent, 0.0) is fused                        # the co-heads' alone
    torch.testing.assert_close(blend_sent_scores(fused, sent, 0.5),             # by hand: sqrt(f x s)
                               torch.tensor([0.09, 0.5, 0.0, 0.6, 0.0]))
    whole = blend_sent_scores(fused, sent, 1.0)    # the sender's score, but only where the fusion kept one
    torch.testing.assert_close(whole, torch.tensor([0.01, 1.0, 0.0, 0.36, 0.0]))
    low, high = blend_sent_scores(fused, sent, 0.1), blend_sent_scores(fused, sent, 0.9)
    assert low[0] > high[0] and low[1] < high[1]   # the larger the weight, the nearer the sent score
    f = fused.clone().requires_grad_()
    blend_sent_scores(f, sent, 0.1).sum().backward()
    assert torch.isfinite(f.grad).all()            # zero scores (padding) give no nan gradient
    with pytest.raises(ValueError, match="weight must lie in"):
        blend_sent_scores(fused, sent, 1.5)
    with pytest.raises(ValueError, match="sent_score_weight must lie in"):
        ModelConfig.tiny(sent_score_weight=-0.1)


def test_a_sent_score_weight_blends_each_slots_fused_score_with_its_senders_and_nothing_else():
    import dataclasses

    from cocmt.fusion import blend_sent_scores

    cfg = dataclasses.replace(ModelConfig.tiny(cohead_residual=True), score_threshold=0.0)
    plain = build_fusion(cfg, 0).eval()
    blended = build_fusion(dataclasses.replace(cfg, sent_score_weight=0.3), 0).eval()
    g = torch.Generator().manual_seed(8)
    for head in plain.eqformer.heads:   # co-heads that rescore (zero residuals would return the sent scores)
        head.cls[-1].weight.data.copy_(torch.randn(head.cls[-1].weight.shape, generator=g))
    blended.load_state_dict(plain.state_dict(), strict=True)     # no weights of its own
    ego, cav = message(4, pose(0.0, 0.0, 0.0), 0), message(3, pose(4.0, 2.0, 0.5), 1, agent=1)
    with torch.no_grad():
        a, b = plain([[ego, cav]]), blended([[ego, cav]])
    torch.testing.assert_close(a.layer_codes, b.layer_codes)
    torch.testing.assert_close(a.layer_logits, b.layer_logits)
    sent = torch.cat([ego.scores, cav.scores])
    assert not torch.allclose(a.scores[0, a.valid[0]], sent, atol=1e-3)   # the fusion did rescore
    torch.testing.assert_close(b.scores[0, b.valid[0]], blend_sent_scores(a.scores[0, a.valid[0]], sent, 0.3))
