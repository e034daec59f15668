"""What the fusion adds to its own inputs, on dataset frames.

For each frame of the dataset directories, every agent's stage-1 message (the ego's N
queries, each CAV's top k with their boxes) goes through the fusion once, and the same
post-processing (score cut, the merging NMS, the ego's own box dropped) scores:

- ``no fusion``: the ego's own queries' boxes and scores;
- ``late fusion, merged``: each agent's message boxes post-processed in its own frame (a
  CAV's are its top k), then pooled in the ego's by the merging NMS: ``late_merged`` of a
  run, read from the same messages;
- ``bypass``: every fused slot's prior, the box and score its sender reported; this is
  late fusion of the messages' boxes with the merging NMS, the co-heads skipped;
- ``fused``: the co-heads' boxes and scores of the last EQFormer layer, and of each layer;
- ``fused boxes, sent scores`` and ``sent boxes, fused scores``: which half moves AP;
- ``fused, class scores`` (a model with a quality head): the fused boxes scored by the
  co-heads' class scores alone, without the predicted quality; ``fused, predicted-best
  pick``: each cluster of the merging NMS reports its member the head predicts best
  placed instead of the score-weighted mean; and how the predicted quality correlates
  with the true IoU over the slots within IoU 0.3 of an object; ``fused, merge x
  quality^p``: each cluster's boxes averaged with weights score x quality ** p;
- ``fused, sent-score w=W`` (``--sent-score-weights``, by default the scenario's
  ``model.sent_score_weight``, what cosim's runs score): each fused score blended with the
  score its sender sent, fused ** (1 - w) x sent ** w (``cocmt.fusion.blend_sent_scores``);
- ``fused, oracle pick``: each object's cluster in the merging NMS reports its member box
  truly best placed (its IoU with the objects, ``cocmt.boxes.merge_bev``'s quality), the
  most a choice among the boxes the fusion holds can give;
- for each object, whether some slot's box reaches BEV IoU 0.7 before and after the
  co-heads (``reach``): boxes the co-heads could rank, against those they were handed;
  and whether a detection the post-processing keeps does, for the bypass and the fusion:
  what the NMS's choice of box costs;
- how far the co-heads move a confident slot's box (fused score above 0.3) from its
  sent box, and with view merging (``cocmt.viewmerge``) the mean BEV IoU with its
  object of each slot sent above 0.2 near one (IoU 0.3), sent and merged.

    .venv/bin/python benchmarks/bench_fusion.py DATA_DIR [DATA_DIR ...] [--checkpoint PATH]
        [--frames 100] [--k 50] [--detections DIR] [--merge-iou 0.5] [--sent-score-weights W ...]

``fused`` is the checkpoint's own scoring (its config's sent-score weight, 0 in every
shipped file); the run's CoCMT is the ``fused, sent-score w=`` row of the scenario's weight.

``--detections`` keeps the stage-1 messages on disk (``cosim.learn.stagecache``), as
``cosim train --option detections_dir=DIR`` does, so reruns on one detector cost only
the fusion.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from common import ROOT

from cocmt.boxes import bev_iou, relative_pose
from cocmt.checkpoint import detector_digest, load_checkpoint
from cocmt.evaluate import APAccumulator
from cocmt.fusion import blend_sent_scores
from cocmt.heads import codes_to_boxes, foreground_scores
from cocmt.late import AgentDetections, late_fusion
from cocmt.losses import QUALITY_MIN_IOU
from cocmt.postprocess import drop_own_box, postprocess
from cosim.core.config import ModelSettings
from cosim.core.runtime import flush_denormals
from cosim.learn.frames import FrameStore, stage2_sample
from cosim.learn.stagecache import DetectionStore
from cosim.learn.training import TrainConfig, stored_detections

REACH_IOU = 0.7
MOVED_SCORE = 0.3   # a confident slot, for how far the co-heads move boxes
VIEW_SCORE = 0.2    # a view worth merging (the score mask's theta)


def frame_picks(store: FrameStore, frames: int) -> np.ndarray:
    """``frames`` frame indices spread evenly over ``store``."""
    return np.linspace(0, len(store) - 1, min(frames, len(store))).astype(int)


def evaluate(model, store: FrameStore, *, frames: int, k: int, disk: DetectionStore | None,
             merge_iou: float, quality_powers: tuple[float, ...] = (1.0, 2.0, 4.0),
             sent_score_weights: tuple[float, ...] = ()) -> tuple[dict[str, APAccumulator], tuple]:
    """The rows of this module over ``frames`` frames of ``store``: {name: APAccumulator},
    and (objects, objects a sent box reaches, objects a fused box reaches, {"bypass",
    "fused": objects a box kept by the post-processing reaches}, the correlation of the
    predicted quality with the true IoU or None, the confident slots' centre moves (m),
    and with view merging the (views, 2) sent and merged IoUs, else None)."""
    cfg = model.config
    train_cfg = TrainConfig(stage=2, cav_k=k)
    layers = cfg.eqformer_layers
    names = ["no fusion", "late fusion, merged", "bypass", "fused", "fused boxes, sent scores",
             "sent boxes, fused scores"]
    names += [f"fused, layer {i + 1}" for i in range(layers - 1)]
    blended = {f"fused, sent-score w={w:g}": w for w in sent_score_weights}
    names += list(blended)
    rated = model.fusion.quality is not None
    weighted = [f"fused, merge x quality^{p:g}" for p in quality_powers]
    names += (["fused, class scores", "fused, predicted-best pick"] + weighted) * rated + ["fused, oracle pick"]
    acc = {name: APAccumulator() for name in names}
    reach_in = reach_out = objects = 0
    kept_reach = {"bypass": 0, "fused": 0}
    predicted, placed_near = [], []   # quality against the true IoU, slots near an object
    moved, merged_iou = [], []   # centre moves of confident slots; (sent, merged) IoU of views
    for index in frame_picks(store, frames):
        det = stored_detections(model, store, (int(index), False), train_cfg, disk)
        truth = stage2_sample(store.frame(int(index)), cfg.range_xy_m, cfg.max_agents, targets="all")
        with torch.no_grad():   # packed once: the priors and the fusion read the same batch
            batch = model.fusion.pack([det.messages])
            fused = model.fusion.forward_packed(batch)
        valid = fused.valid[0]
        prior_codes = batch.prior_codes if batch.prior_codes is not None else fused.layer_codes[0]
        prior_boxes = codes_to_boxes(prior_codes[0][valid]).double().numpy()
        prior_scores = batch.scores[0][valid].double().numpy()
        fused_boxes = codes_to_boxes(fused.layer_codes[-1, 0][valid]).double().numpy()
        fused_scores = fused.scores[0][valid].double().numpy()
        placed = (bev_iou(fused_boxes, truth.targets).max(1) if len(truth.targets) and len(fused_boxes)
                  else np.zeros(len(fused_boxes)))
        ego = det.messages[0]
        candidates = {
            "no fusion": (codes_to_boxes(ego.codes).double().numpy(), ego.scores.double().numpy()),
            "bypass": (prior_boxes, prior_scores),
            "fused": (fused_boxes, fused_scores),
            "fused boxes, sent scores": (fused_boxes, prior_scores),
            "sent boxes, fused scores": (prior_boxes, fused_scores),
            "fused, oracle pick": (fused_boxes, fused_scores, placed),
        }
        for name, w in blended.items():   # on the checkpoint's scores, as a run blends them
            candidates[name] = (fused_boxes, blend_sent_scores(torch.from_numpy(fused_scores),
                                                               torch.from_numpy(prior_scores), w).numpy())
        if rated:  # scores = sqrt(class x quality), and quality > 0
            quality = fused.quality[0][valid].double().numpy()
            candidates["fused, class scores"] = (fused_boxes, fused_scores ** 2 / quality)
            candidates["fused, predicted-best pick"] = (fused_boxes, fused_scores, quality)
            for name, power in zip(weighted, quality_powers):
                candidates[name] = (fused_boxes, fused_scores, quality, power)
            near = placed >= QUALITY_MIN_IOU
            predicted.append(quality[near])
            placed_near.append(placed[near])
        for i in range(layers - 1):
            scores = foreground_scores(fused.layer_logits[i, 0][valid], cfg.classification)
            candidates[f"fused, layer {i + 1}"] = (codes_to_boxes(fused.layer_codes[i, 0][valid]).double().numpy(),
                                                   scores.double().numpy())
        late = _late_merged(det.messages, cfg, merge_iou)
        acc["late fusion, merged"].add(*drop_own_box(*late, truth.own_box), truth.targets)
        for name, (boxes, scores, *quality) in candidates.items():
            kept = postprocess(boxes, scores, score_threshold=cfg.detection_threshold, nms_iou=0.15,
                               top=300, range_m=cfg.range_xy_m, merge_iou=merge_iou,
                               quality=quality[0] if quality else None,
                               quality_power=quality[1] if len(quality) > 1 else math.inf)
            kept = drop_own_box(*kept, truth.own_box)
            acc[name].add(*kept, truth.targets)
            if name in kept_reach and len(truth.targets) and len(kept[0]):
                kept_reach[name] += int((bev_iou(truth.targets, kept[0]).max(1) >= REACH_IOU).sum())
        confident = fused_scores > MOVED_SCORE
        moved.append(np.linalg.norm(fused_boxes[confident, :2] - prior_boxes[confident, :2], axis=1))
        if len(truth.targets):
            sent_iou = bev_iou(prior_boxes, truth.targets)   # (slots, objects)
            objects += len(truth.targets)
            reach_in += int((sent_iou.max(0, initial=0) >= REACH_IOU).sum())
            reach_out += int((bev_iou(truth.targets, fused_boxes).max(1, initial=0) >= REACH_IOU).sum())
            if fused.merged_codes is not None:
                merged_boxes = codes_to_boxes(fused.merged_codes[0][valid]).double().numpy()
                best = sent_iou.max(1, initial=0)
                view = (prior_scores >= VIEW_SCORE) & (best >= QUALITY_MIN_IOU)
                merged_iou.append(np.stack([best[view], bev_iou(merged_boxes[view], truth.targets).max(1)], 1))
    correlation = (float(np.corrcoef(np.concatenate(predicted), np.concatenate(placed_near))[0, 1])
                   if rated else None)
    moves = np.concatenate(moved)
    views = np.concatenate(merged_iou) if merged_iou else None
    return acc, (objects, reach_in, reach_out, kept_reach, correlation, moves, views)


def _late_merged(messages, cfg, merge_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """Late fusion with the merging NMS over the boxes the messages carry."""
    def own(m) -> tuple[np.ndarray, np.ndarray]:
        return postprocess(codes_to_boxes(m.codes).double().numpy(), m.scores.double().numpy(),
                           score_threshold=cfg.detection_threshold, nms_iou=0.15, top=300,
                           range_m=cfg.range_xy_m)

    ego_pose = messages[0].pose_matrix()
    sent = [AgentDetections(*own(m), relative_pose(m.pose_matrix(), ego_pose)) for m in messages[1:]]
    return late_fusion(*own(messages[0]), sent, nms_iou=0.15, range_m=cfg.range_xy_m,
                       merge_iou=merge_iou)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, nargs="+")
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "cocmt-cpu.pt")
    parser.add_argument("--frames", type=int, default=100, help="frames, spread evenly over the data")
    parser.add_argument("--k", type=int, default=50, help="queries per CAV message")
    parser.add_argument("--detections", type=Path, default=None, help="stage-1 messages kept here")
    parser.add_argument("--merge-iou", type=float, default=0.5,
                        help="the NMS's merge IoU (cosim's model.merge_iou); 1 for plain NMS")
    parser.add_argument("--quality-powers", type=float, nargs="*", default=[1.0, 2.0, 4.0],
                        help="powers p of the `fused, merge x quality^p` rows (a quality head)")
    parser.add_argument("--sent-score-weights", type=float, nargs="*",
                        default=[ModelSettings().sent_score_weight],
                        help="weights w of the `fused, sent-score w=` rows (cosim's model.sent_score_weight)")
    args = parser.parse_args()
    flush_denormals()
    model = load_checkpoint(args.checkpoint).model.eval()
    if model.config.sent_score_weight:
        parser.error(f"{args.checkpoint}: its config blends sent scores already "
                     f"(sent_score_weight {model.config.sent_score_weight}); the rows blend the co-heads' own")
    store = FrameStore(args.data)
    disk = DetectionStore(args.detections, detector_digest(model)) if args.detections else None
    acc, (objects, reach_in, reach_out, kept_reach, correlation, moves, views) = evaluate(
        model, store, frames=args.frames, k=args.k, disk=disk, merge_iou=args.merge_iou,
        quality_powers=tuple(args.quality_powers), sent_score_weights=tuple(args.sent_score_weights))
    print(f"{min(args.frames, len(store))} frames of {', '.join(map(str, args.data))}; k = {args.k}; "
          f"{objects} objects")
    print(f"{'':28s} AP@0.3 AP@0.5 AP@0.7")
    for name, a in acc.items():
        ap = a.ap()
        print(f"{name:28s} {ap[0.3]:.3f}  {ap[0.5]:.3f}  {ap[0.7]:.3f}")
    print(f"objects some slot reaches at IoU {REACH_IOU}: sent boxes {reach_in / max(objects, 1):.3f}, "
          f"fused boxes {reach_out / max(objects, 1):.3f}")
    print(f"objects a kept detection reaches at IoU {REACH_IOU}: bypass "
          f"{kept_reach['bypass'] / max(objects, 1):.3f}, fused {kept_reach['fused'] / max(objects, 1):.3f}")
    print(f"slots fused above {MOVED_SCORE}: {len(moves)}, their centres moved by the co-heads "
          f"{moves.mean() if len(moves) else 0.0:.4f} m on average (median {np.median(moves) if len(moves) else 0.0:.4f} m)")
    if views is not None:
        print(f"views sent above {VIEW_SCORE} within IoU {QUALITY_MIN_IOU} of an object: {len(views)}, mean BEV IoU "
              f"sent {views[:, 0].mean():.3f}, merged {views[:, 1].mean():.3f}")
    if correlation is not None:
        print(f"correlation of the predicted quality with the true IoU, slots within IoU "
              f"{QUALITY_MIN_IOU} of an object: {correlation:.2f}")


if __name__ == "__main__":
    main()
