"""Why a CAV's map is made turned to the ego's heading: stage 1's layers on maps in three frames.

On validation frames (a dataset written by ``cosim dataset``, seed 100 by default),
with the shipped detector's BEV stage and its own detection layers, untrained on
fused maps, AP@0.3 / 0.5 / 0.7 against the frame's whole ground truth:

* ``cav boxes moved``: one CAV's (the first) stage-1 boxes moved into the ego frame by
  the poses, the reference for what its map holds;
* ``cav map, own frame, warped``: its map made in its own sensor frame and warped into
  the ego's grid by the relative pose (rotation and shift), then the detection layers;
  and the median distance of those boxes to the nearest car, by the heading the two
  frames differ by;
* ``cav map, turned to the ego``: its map made from its cloud turned to the ego's
  heading, warped by the shift alone;
* ``ego alone, own frame`` / ``ego alone, world axes``: the ego's own map as stage 1 makes
  it, and made from its cloud turned to the world's axes (what a receiver-independent
  map would cost the ego itself);
* ``attfuse, untrained``: every agent's map turned to the ego, fused per cell, before
  stage 3 trained anything.

    .venv/bin/python benchmarks/bench_map_frames.py [--data data/intersection/val-s100] [--frames 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np
import torch
from common import ROOT

from cocmt.boxes import relative_pose, transform_boxes
from cocmt.checkpoint import load_checkpoint
from cocmt.evaluate import APAccumulator
from cocmt.mapfusion import bev_maps, turn, turned_to, warp_maps, yaw_of
from cocmt.model import build_model
from cocmt.postprocess import drop_own_box
from cosim.learn.frames import FrameStore, stage2_sample
from cosim.learn.mapstage import batch_inputs, held_cells, map_sample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(ROOT / "data" / "intersection" / "val-s100"))
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "cocmt-cpu.pt"))
    args = parser.parse_args()
    base = load_checkpoint(Path(args.checkpoint)).model
    model = build_model(dataclasses.replace(base.config, map_fusion=True), 0)
    model.load_state_dict(base.state_dict(), strict=False)
    model.maps.start_from(model.detector)
    model.eval()
    range_m, side = model.config.range_xy_m, model.config.token_grid_size
    store = FrameStore([Path(args.data)])
    names = ("cav boxes moved", "cav map, own frame, warped", "cav map, turned to the ego",
             "ego alone, own frame", "ego alone, world axes", "attfuse, untrained")
    accs = {n: APAccumulator() for n in names}
    errors: dict[int, list[float]] = {}
    everything = torch.ones(1, side, side, dtype=torch.bool)
    no_points = torch.zeros(0, 4), torch.zeros(0, dtype=torch.long)
    with torch.no_grad():
        for index in np.linspace(0, len(store) - 1, args.frames).astype(int):
            sample = stage2_sample(store.frame(int(index)), range_m, model.config.max_agents,
                                   targets="all")
            targets, own = sample.targets, sample.own_box
            ego_cloud = torch.from_numpy(sample.clouds[0])
            ego_points = (ego_cloud, torch.zeros(len(ego_cloud), dtype=torch.long))

            def scored(name, out, boxes_to_ego=None):
                boxes, scores = model.single_boxes(out, 0)
                if boxes_to_ego is not None:
                    boxes = transform_boxes(boxes, boxes_to_ego)
                    keep = (np.abs(boxes[:, :2]) <= range_m).all(1)
                    boxes, scores = boxes[keep], scores[keep]
                accs[name].add(*drop_own_box(boxes, scores, own), targets)
                return boxes, scores

            own_maps, _ = bev_maps(model.detector, [ego_cloud])
            scored("ego alone, own frame", model.maps.detection.decode(own_maps, *ego_points))
            yaw = yaw_of(sample.poses[0])
            aligned = ego_cloud.clone()
            aligned[:, :2] = aligned[:, :2] @ torch.as_tensor(turn(yaw)[:2, :2], dtype=torch.float32).T
            world, _ = bev_maps(model.detector, [aligned])
            scored("ego alone, world axes",
                   model.maps.detection.decode(world, aligned, ego_points[1]), turn(-yaw))
            scored("attfuse, untrained",
                   model.maps(*batch_inputs([s := map_sample(model, sample)], [held_cells(s, None)])))
            if len(sample.clouds) < 2:
                continue
            cav_cloud = torch.from_numpy(sample.clouds[1])
            to_ego = relative_pose(sample.poses[1], sample.poses[0])
            det = model.detect([cav_cloud])
            scored("cav boxes moved", det, to_ego)
            cav_map, _ = bev_maps(model.detector, [cav_cloud])
            warped, _ = warp_maps(cav_map, everything, torch.from_numpy(to_ego).float()[None], range_m)
            boxes, scores = scored("cav map, own frame, warped",
                                   model.maps.detection.decode(warped, *no_points))
            turned_map, _ = bev_maps(model.detector, [turned_to(cav_cloud, sample.poses[1], sample.poses[0])])
            shift = s.transforms[1:2]
            warped, _ = warp_maps(turned_map, everything, shift, range_m)
            scored("cav map, turned to the ego", model.maps.detection.decode(warped, *no_points))
            confident = boxes[scores > 0.3]
            if len(confident) and len(targets):
                distance = np.linalg.norm(confident[:, None, :2] - targets[None, :, :2], axis=2).min(1)
                heading = round(abs(math.degrees(math.atan2(to_ego[1, 0], to_ego[0, 0]))) / 45) * 45
                errors.setdefault(heading, []).extend(distance.tolist())
    print(f"{Path(args.data).name}, {args.frames} frames: AP@0.3 / 0.5 / 0.7")
    for name, acc in accs.items():
        ap = acc.ap()
        print(f"  {name:<28} {ap[0.3]:.3f} / {ap[0.5]:.3f} / {ap[0.7]:.3f}")
    print("CAV map in its own frame, warped: median distance of its boxes (score > 0.3) to "
          "the nearest car, by the heading the frames differ by")
    for heading in sorted(errors):
        print(f"  {heading:>4} deg: {np.median(errors[heading]):.2f} m over {len(errors[heading])} boxes")


if __name__ == "__main__":
    main()
