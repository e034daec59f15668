"""What the fusion adds to its own inputs, on dataset frames.

For each frame of the dataset directories, every agent's stage-1 message (the ego's N
queries, each CAV's top k with their boxes) goes through the fusion once, and the same
post-processing (score cut, the merging NMS, the ego's own box dropped) scores:

- ``no fusion``: the ego's own queries' boxes and scores;
- ``bypass``: every fused slot's prior, the box and score its sender reported; this is
  late fusion of the messages' boxes with the merging NMS, the co-heads skipped;
- ``fused``: the co-heads' boxes and scores of the last EQFormer layer, and of each layer;
- ``fused boxes, sent scores`` and ``sent boxes, fused scores``: which half moves AP;
- for each object, whether some slot's box reaches BEV IoU 0.7 before and after the
  co-heads (``reach``): boxes the co-heads could rank, against those they were handed;
  and whether a detection the post-processing keeps does, for the bypass and the fusion:
  what the NMS's choice of box costs.

    .venv/bin/python benchmarks/bench_fusion.py DATA_DIR [DATA_DIR ...] [--checkpoint PATH]
        [--frames 100] [--k 50] [--detections DIR] [--merge-iou 0.5]

``--detections`` keeps the stage-1 messages on disk (``cosim.learn.stagecache``), as
``cosim train --option detections_dir=DIR`` does, so reruns on one detector cost only
the fusion.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from common import ROOT

from cocmt.boxes import bev_iou
from cocmt.checkpoint import detector_digest, load_checkpoint
from cocmt.evaluate import APAccumulator
from cocmt.heads import codes_to_boxes, foreground_scores
from cocmt.postprocess import drop_own_box, postprocess
from cosim.core.runtime import flush_denormals
from cosim.learn.frames import FrameStore, stage2_sample
from cosim.learn.stagecache import DetectionStore
from cosim.learn.training import TrainConfig, stored_detections

REACH_IOU = 0.7


def frame_picks(store: FrameStore, frames: int) -> np.ndarray:
    """``frames`` frame indices spread evenly over ``store``."""
    return np.linspace(0, len(store) - 1, min(frames, len(store))).astype(int)


def evaluate(model, store: FrameStore, *, frames: int, k: int, disk: DetectionStore | None,
             merge_iou: float) -> tuple[dict[str, APAccumulator], tuple]:
    """The rows of this module over ``frames`` frames of ``store``: {name: APAccumulator},
    and (objects, objects a sent box reaches, objects a fused box reaches, {"bypass",
    "fused": objects a box kept by the post-processing reaches})."""
    cfg = model.config
    train_cfg = TrainConfig(stage=2, cav_k=k)
    layers = cfg.eqformer_layers
    names = ["no fusion", "bypass", "fused", "fused boxes, sent scores", "sent boxes, fused scores"]
    names += [f"fused, layer {i + 1}" for i in range(layers - 1)]
    acc = {name: APAccumulator() for name in names}
    reach_in = reach_out = objects = 0
    kept_reach = {"bypass": 0, "fused": 0}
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
        ego = det.messages[0]
        candidates = {
            "no fusion": (codes_to_boxes(ego.codes).double().numpy(), ego.scores.double().numpy()),
            "bypass": (prior_boxes, prior_scores),
            "fused": (fused_boxes, fused_scores),
            "fused boxes, sent scores": (fused_boxes, prior_scores),
            "sent boxes, fused scores": (prior_boxes, fused_scores),
        }
        for i in range(layers - 1):
            scores = foreground_scores(fused.layer_logits[i, 0][valid], cfg.classification)
            candidates[f"fused, layer {i + 1}"] = (codes_to_boxes(fused.layer_codes[i, 0][valid]).double().numpy(),
                                                   scores.double().numpy())
        for name, (boxes, scores) in candidates.items():
            kept = postprocess(boxes, scores, score_threshold=cfg.detection_threshold, nms_iou=0.15,
                               top=300, range_m=cfg.range_xy_m, merge_iou=merge_iou)
            kept = drop_own_box(*kept, truth.own_box)
            acc[name].add(*kept, truth.targets)
            if name in kept_reach and len(truth.targets) and len(kept[0]):
                kept_reach[name] += int((bev_iou(truth.targets, kept[0]).max(1) >= REACH_IOU).sum())
        if len(truth.targets):
            objects += len(truth.targets)
            reach_in += int((bev_iou(truth.targets, prior_boxes).max(1, initial=0) >= REACH_IOU).sum())
            reach_out += int((bev_iou(truth.targets, fused_boxes).max(1, initial=0) >= REACH_IOU).sum())
    return acc, (objects, reach_in, reach_out, kept_reach)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, nargs="+")
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "cocmt-cpu.pt")
    parser.add_argument("--frames", type=int, default=100, help="frames, spread evenly over the data")
    parser.add_argument("--k", type=int, default=50, help="queries per CAV message")
    parser.add_argument("--detections", type=Path, default=None, help="stage-1 messages kept here")
    parser.add_argument("--merge-iou", type=float, default=0.5,
                        help="the NMS's merge IoU (cosim's model.merge_iou); 1 for plain NMS")
    args = parser.parse_args()
    flush_denormals()
    model = load_checkpoint(args.checkpoint).model.eval()
    store = FrameStore(args.data)
    disk = DetectionStore(args.detections, detector_digest(model)) if args.detections else None
    acc, (objects, reach_in, reach_out, kept_reach) = evaluate(model, store, frames=args.frames, k=args.k,
                                                   disk=disk, merge_iou=args.merge_iou)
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


if __name__ == "__main__":
    main()
