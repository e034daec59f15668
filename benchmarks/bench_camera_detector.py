"""Where CMT-C's detections go wrong: its scores and its placement, on a dataset written with cameras.

For the ego (agent 0) of ``--frames`` frames spread over the dataset, CMT-C runs on its
four images alone, and this prints:

- single-agent AP@0.3/0.5/0.7 against every vehicle in range (as ``cosim train`` logs
  it), with each query scored by the decoder's class head, by the image centre head at
  its token, and by the centre head with only tokens that are 3 x 3 maxima of the
  heat kept (peak-picked queries);
- for each vehicle the cameras see (4 pixels or more), the nearest of the lifted
  proposals (the queries' reference points) and of the decoder's boxes: median error
  along the ray and across it, and the share within 1 and 2 m;
- of the best-scored detections (centre scores, after NMS), the share within 1 and 2 m
  of a vehicle the cameras see.

    .venv/bin/python benchmarks/bench_camera_detector.py MODEL.pt --data data/camera/val-s100
        [--frames 40]

``MODEL.pt`` is a whole checkpoint with a camera detector (what ``cosim train
--option modality=camera`` writes).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cocmt.camera_detector import lift_tokens
from cocmt.camera_position import token_pixels
from cocmt.checkpoint import load_checkpoint
from cocmt.evaluate import APAccumulator
from cocmt.heads import foreground_scores
from cocmt.image_backbone import STRIDE
from cocmt.postprocess import drop_own_box
from cosim.core.runtime import flush_denormals
from cosim.learn.frames import FrameStore, camera_sample, stage2_sample

SCORINGS = ("class head", "centre head", "centre, peaks only")
TOPS = (50, 100, 200)


def scorings(det, classification: str) -> dict[str, torch.Tensor]:
    """(1, Q) scores of the queries under each scoring; queries are in descending heat order."""
    heat = det.image_heat
    b, c, h, w = heat.shape
    ranked = heat.flatten(1).topk(det.scores.shape[1], dim=1)
    peak = (heat == F.max_pool2d(heat.view(b * c, 1, h, w), 3, 1, 1).view(b, c, h, w)).flatten(1)
    centre = ranked.values.sigmoid()
    return {"class head": foreground_scores(det.layer_logits[-1], classification), "centre head": centre,
            "centre, peaks only": centre * torch.gather(peak, 1, ranked.indices)}


def proposals(det, intrinsics: torch.Tensor, to_sensor: torch.Tensor) -> np.ndarray:
    """(Q, 3) the lifted reference points of the ego's queries, sensor frame."""
    _, c, h, w = det.image_heat.shape
    top = det.image_heat.flatten(1).topk(det.scores.shape[1], dim=1).indices
    place = det.image_place.reshape(1, c * h * w, 3)
    return lift_tokens(top, place, token_pixels(h, w, STRIDE), intrinsics, to_sensor)[0].numpy()


def nearest_errors(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(M, 3) for each target: |error| along its ray and across it, and distance, to the nearest point."""
    rows = []
    for g in targets:
        d = np.hypot(points[:, 0] - g[0], points[:, 1] - g[1])
        j = int(d.argmin())
        ray = g[:2] / np.hypot(g[0], g[1])
        diff = points[j, :2] - g[:2]
        rows.append((abs(diff @ ray), abs(diff @ np.array([-ray[1], ray[0]])), d[j]))
    return np.array(rows).reshape(-1, 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=40, help="frames spread over the dataset")
    args = parser.parse_args()
    flush_denormals()
    model = load_checkpoint(args.model).model.eval()
    if model.camera is None:
        parser.error(f"{args.model}: no camera detector in this checkpoint")
    store = FrameStore([args.data])
    range_m = model.config.range_xy_m
    accs = {name: APAccumulator() for name in SCORINGS}
    ranked, errors = [], {"proposals": [], "decoder boxes": []}
    for index in np.linspace(0, len(store) - 1, args.frames).astype(int).tolist():
        frame = store.frame(index)
        sample = stage2_sample(frame, range_m, model.config.max_agents, targets="all")
        cams = camera_sample(frame, 0, range_m)
        images, intrinsics, to_sensor = (torch.from_numpy(getattr(cams, name))[None].float()
                                         for name in ("images", "intrinsics", "cam_to_sensor"))
        with torch.no_grad():
            det = model.detect_images(images, intrinsics, to_sensor)
        scored = {name: dataclasses.replace(det, scores=scores)
                  for name, scores in scorings(det, model.config.classification).items()}
        for name, one in scored.items():
            accs[name].add(*drop_own_box(*model.single_boxes(one, 0), sample.own_box), sample.targets)
        boxes, scores = model.single_boxes(scored["centre head"], 0)
        seen = cams.targets
        for box, score in zip(np.asarray(boxes), np.asarray(scores)):
            d = np.hypot(seen[:, 0] - box[0], seen[:, 1] - box[1]).min() if len(seen) else np.inf
            ranked.append((score, d))
        if len(seen):
            errors["proposals"].append(nearest_errors(proposals(det, intrinsics, to_sensor), seen))
            errors["decoder boxes"].append(nearest_errors(det.centres[0].numpy(), seen))
    print(f"{args.model}: {args.frames} frames of {args.data}, the ego's cameras alone")
    print(f"{'scoring':<20} AP@0.3  AP@0.5  AP@0.7")
    for name, acc in accs.items():
        ap = acc.ap()
        print(f"{name:<20} {ap[0.3]:6.3f}  {ap[0.5]:6.3f}  {ap[0.7]:6.3f}")
    print("\nnearest to each vehicle the cameras see:")
    print(f"{'':<15} vehicles  |along ray| m  |across| m  within 1 m  within 2 m")
    for name, rows in errors.items():
        e = np.concatenate(rows)
        print(f"{name:<15} {len(e):8d}  {np.median(e[:, 0]):12.2f}  {np.median(e[:, 1]):9.2f}  "
              f"{(e[:, 2] < 1).mean():10.2f}  {(e[:, 2] < 2).mean():10.2f}")
    r = np.array(ranked)
    r = r[np.argsort(-r[:, 0], kind="stable")]
    print(f"\nbest-scored detections (centre head, {len(r) / args.frames:.1f} a frame):")
    for top in TOPS:
        if top <= len(r):
            print(f"top {top:4d}: score >= {r[top - 1, 0]:.3f}, within 1 m {(r[:top, 1] < 1).mean():.2f}, "
                  f"within 2 m {(r[:top, 1] < 2).mean():.2f}")


if __name__ == "__main__":
    main()
