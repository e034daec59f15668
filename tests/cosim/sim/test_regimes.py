"""End to end in the regimes that matter: ground truth in range, scored against detections
placed by hand, and a deadline that the load makes fragments miss.

Real SUMO, LiDAR, a tiny real CoCMT, codec, channel and Zenoh sessions, as in
``test_runner.py``; what is asserted is worked out here from the run's own tables.
"""

from pathlib import Path

import numpy as np
import pytest

from cocmt.boxes import bev_iou, relative_pose, transform_boxes
from cocmt.model import CoCMT
from cosim import wire
from cosim.core.config import load_scenario
from cosim.scene.perception import Perception
from cosim.sim.runner import run

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
FRAMES = 4
# Seed 1, 40 s in: three vehicles ahead of, beside and behind the ego lie inside the tiny
# model's 12.8 m square in every one of the first four frames.
SCENE = {"seed": 1, "traffic.warmup": "40s", "lidar.beams": 8, "evaluation.range": "12.8m",
         "channel.medium.rate": "27Mbps", "channel.loss.model": "bernoulli",
         "channel.loss.probability": 0.5, "channel.deadline": "1s", "run.ladder": [1.0],
         # messages sized by the budget alone, at fp32: the regimes below count their bits
         "channel.sizing.policy": "fixed", "channel.codec.precisions": ["fp32"]}
NOTHING = (np.zeros((0, 7)), np.zeros(0))


class PlacedDetections(CoCMT):
    """The tiny model, with stage-1 detections placed by hand: agent ``slot`` reports
    ``placed[frame][slot]`` (boxes, scores) in its own frame, nothing where none is placed.

    Stage 1 runs once per frame, every agent in one batch (slot order), so each
    ``detect`` call opens the next frame. Fusion is the tiny model's own.
    """

    def __init__(self, model: CoCMT, placed: list[dict[int, tuple[np.ndarray, np.ndarray]]]):
        super().__init__(model.config, model.detector, model.fusion)
        self.placed, self.frame = placed, -1

    def detect(self, clouds):
        self.frame += 1
        return super().detect(clouds)

    def single_boxes(self, output, index, **kwargs):
        return self.placed[self.frame].get(index, NOTHING)


def ap_by_hand(ranked: list[tuple[float, bool]], n_gt: int) -> float:
    """VOC all-point AP from (score, true positive) pairs: each true positive adds
    1 / n_gt of recall at the best precision reached at its rank or any lower one."""
    ranked = sorted(ranked, key=lambda d: -d[0])
    precision, hits = [], 0
    for rank, (_, hit) in enumerate(ranked, start=1):
        hits += hit
        precision.append(hits / rank)
    return sum(max(precision[i:]) for i, (_, hit) in enumerate(ranked) if hit) / n_gt


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_ap_of_detections_placed_by_hand_on_frames_with_ground_truth(model, cache, tmp_path):
    """The ego reports copies of some ground-truth boxes (true positives at every IoU
    threshold), boxes on empty road (false positives) and, in frame 0, its own box (which
    ``drop_self`` removes); CAV 1 reports every ground-truth box, which late fusion adds
    where its message arrived. AP is then a matter of ranks, worked out below."""
    scenario = load_scenario(SCENARIO, SCENE)
    truth = list(Perception(scenario, model, seed=scenario.seed, checkpoint_hash="tiny",
                            use_cache=False).frames(FRAMES))
    assert [len(f.gt_boxes) for f in truth] == [3] * FRAMES
    assert all(len(f.agents) >= 2 for f in truth)
    # ego detections per frame: (ground-truth index or None for empty road, score)
    reports = [[(0, 0.9), (1, 0.8), (2, 0.7)],
               [(0, 0.95), (None, 0.85)],
               [],
               [(None, 0.99), (1, 0.6), (2, 0.5)]]
    placed = []
    for f, reported in zip(truth, reports):
        road = f.own_box.copy()
        road[1] -= 9.0                                   # beside the ego, where no vehicle is
        assert bev_iou(road[None], np.vstack([f.gt_boxes, f.own_box])).max() == 0.0
        boxes = np.array([f.gt_boxes[g] if g is not None else road for g, _ in reported]
                         ).reshape(-1, 7)
        scores = np.array([s for _, s in reported])
        if f.frame == 0:                                 # the ego's own box, scored highest
            boxes, scores = np.vstack([f.own_box, boxes]), np.concatenate([[1.0], scores])
        to_cav = relative_pose(f.agents[0].pose, f.agents[1].pose)
        placed.append({0: (boxes, scores),
                       1: (transform_boxes(f.gt_boxes, to_cav), np.full(3, 0.3))})

    oracle = PlacedDetections(model, placed).eval()
    result = run(scenario, out=tmp_path / "run", model=oracle, checkpoint_hash="placed",
                 frames=FRAMES, budget_bits=0.15e6, use_cache=False)
    frames, links = result.frames, result.links
    assert (frames["gt"] == 3).all() and result.summary["frames"] == FRAMES

    ego_ranked = [(s, g is not None) for reported in reports for g, s in reported]
    # 0.99 FP, 0.95 TP, 0.9 TP, 0.85 FP, 0.8, 0.7, 0.6, 0.5 TP: six of twelve boxes found,
    # the envelope at 6/8 from the second rank on: AP = 6/12 * 3/4
    assert ap_by_hand(ego_ranked, 12) == pytest.approx(0.375)
    no_fusion = result.summary["methods"]["no_fusion"]
    for key in ("ap30", "ap50", "ap70"):
        assert no_fusion[key] == pytest.approx(0.375, abs=1e-12), key
    mine = frames[frames.method == "no_fusion"].set_index("frame")
    assert mine.detections.tolist() == [len(r) for r in reports]          # own box dropped
    assert mine.tp70.tolist() == [sum(g is not None for g, _ in r) for r in reports]

    # late fusion: CAV 1's copies of what the ego missed, where its message arrived
    # (duplicates of the ego's own copies lose the NMS to the ego's higher scores)
    late_links = links[(links.method == "late") & (links.slot == 1)].set_index("frame")
    arrived = late_links.bits_delivered > 0
    assert (late_links.fragments == 1).all() and arrived.any() and not arrived.all()
    late_ranked = list(ego_ranked)
    for f, reported in enumerate(reports):
        if arrived[f]:
            seen = {g for g, _ in reported}
            late_ranked += [(0.3, True)] * len({0, 1, 2} - seen)
    late = result.summary["methods"]["late"]
    for key in ("ap30", "ap50", "ap70"):
        assert late[key] == pytest.approx(ap_by_hand(late_ranked, 12), abs=1e-9), key
    assert late["ap50"] != pytest.approx(0.375)          # what arrived made a difference
    for values in result.summary["methods"].values():
        assert all(np.isfinite(values[k]) for k in ("ap30", "ap50", "ap70"))


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_fragments_past_the_deadline_never_reach_the_fusion(model, cache, tmp_path):
    """At 3 Mbps the four CAVs' messages need about 50 ms of air, past a 40 ms deadline,
    so the tail of each is late; 30 % of fragments are also lost. What the ego decoded
    and fused is exactly the fragments that were neither: the bits that crossed Zenoh,
    the queries held and the queries fused say so, and the summary's shares are the
    tables' counts."""
    scenario = load_scenario(SCENARIO, {**SCENE, "channel.medium.rate": "3Mbps",
                                        "channel.deadline": "40ms",
                                        "channel.loss.probability": 0.3})
    result = run(scenario, out=tmp_path / "run", model=model, checkpoint_hash="tiny",
                 frames=FRAMES, budget_bits=0.15e6)
    links, frames, summary = result.links, result.frames, result.summary["methods"]
    assert (links.malformed == 0).all() and (frames["gt"] > 0).all()
    mtu, width = scenario.channel.codec.mtu_bytes, model.config.width
    for name, kind in (("cocmt", "query"), ("late", "box")):
        rows = links[links.method == name]
        sizes = dict(kind=kind, width=width, mtu_bytes=mtu)
        per = wire.items_per_fragment(kind, "fp32", width, mtu)
        header_bits = wire.encoded_bits(0, **sizes)            # one fragment without items
        item_bits = wire.encoded_bits(1, **sizes) - header_bits
        arrived = rows.fragments - rows.lost - rows.late
        # each fragment is its header and its items: the bits and items that reached the
        # ego count exactly the fragments neither lost nor late
        assert (rows.bits_delivered == arrived * header_bits + rows.items_held * item_bits).all()
        assert (rows.items_held <= np.minimum(rows["items"], per * arrived)).all()
        # nothing lost: the on-time fragments are the first ones sent, all of their items
        whole = rows[rows.lost == 0]
        assert (whole.items_held == np.minimum(whole["items"], per * arrived[whole.index])).all()
        fused = frames[frames.method == name].set_index("frame").queries_fused
        assert fused.tolist() == rows.groupby("frame").items_held.sum().loc[fused.index].tolist()
    cocmt = links[links.method == "cocmt"]
    assert ((cocmt.late > 0) & (cocmt.late < cocmt.fragments)).any()   # messages cut short
    assert ((cocmt.late > 0) & (cocmt.lost > 0)).any() and (cocmt[cocmt.lost == 0].late > 0).any()
    whole = links[links.method == "cocmt_whole"]        # a late chunk loses the message
    assert (whole.items_held == np.where(whole.lost + whole.late == 0, whole["items"], 0)).all()
    assert ((whole.late > 0) & (whole.lost == 0)).any()     # late, nothing lost: still none
    for name, values in summary.items():
        mine = links[links.method == name]
        sent = mine.fragments.sum()
        assert values["late_share"] == pytest.approx(mine.late.sum() / sent if sent else 0.0)
        assert values["loss_share"] == pytest.approx(mine.lost.sum() / sent if sent else 0.0)
        assert (frames[frames.method == name].late.sum() == mine.late.sum())
    assert 0.1 < summary["cocmt"]["late_share"] < 0.9
