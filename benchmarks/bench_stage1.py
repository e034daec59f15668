"""Where the single-agent detector stands: AP and box errors on each agent's own cloud.

For a checkpoint and a dataset directory (``cosim dataset`` output), every agent cloud
of every ``--every``-th frame, against the vehicles that agent's LiDAR hit (the stage-1
training target): AP of the queries, AP of the centre head's own dense boxes, how many
vehicles' centre cells received a query, and the errors of the query nearest each
vehicle (centre, yaw, length, width, IoU; median and 80th percentile), and the same
nearest-query IoU and centre error by the vehicle's distance from the sensor.

    .venv/bin/python benchmarks/bench_stage1.py DATASET_DIR [--checkpoint PATH] [--every 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from common import ROOT

from cocmt.boxes import bev_iou
from cocmt.checkpoint import load_checkpoint
from cocmt.dense import centre_cells
from cocmt.evaluate import APAccumulator
from cocmt.heads import codes_to_boxes
from cocmt.postprocess import postprocess
from cosim.learn.frames import FrameStore, stage1_sample
from cosim.core.runtime import flush_denormals

BANDS_M = ((0.0, 15.0), (15.0, 30.0), (30.0, 75.0))  # 75 > the corner of the 51.2 m square


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "cocmt-cpu.pt")
    parser.add_argument("--every", type=int, default=10, help="use every n-th frame")
    args = parser.parse_args()
    flush_denormals()
    model = load_checkpoint(args.checkpoint).model.eval()
    cfg = model.config
    side = cfg.token_grid_size
    store = FrameStore([args.data])
    queries, dense = APAccumulator(), APAccumulator()
    errors: dict[str, list[float]] = {k: [] for k in ("centre m", "yaw rad", "length m", "width m", "IoU")}
    distances: list[float] = []
    cells = covered = 0
    for i in range(0, len(store), args.every):
        for agent in range(store.agents[i]):
            points, boxes = stage1_sample(store.agent_frame(i, agent), agent, cfg.range_xy_m, None)
            with torch.no_grad():
                out = model.detect([torch.from_numpy(points)])
            queries.add(*model.single_boxes(out, 0), boxes)
            if out.dense_codes is not None:
                own = codes_to_boxes(out.dense_codes[0].reshape(-1, 8)).double().numpy()
                heat = out.heatmap[0].reshape(-1).sigmoid().double().numpy()
                dense.add(*postprocess(own, heat, score_threshold=cfg.detection_threshold, nms_iou=0.15,
                                       top=300, range_m=cfg.range_xy_m), boxes)
                picked = set(out.heatmap[0].reshape(-1).topk(cfg.num_queries).indices.tolist())
                iy, ix, inside = centre_cells(torch.from_numpy(boxes).float(), side, cfg.range_xy_m)
                centre_tokens = (iy * side + ix)[inside].tolist()
                cells += len(centre_tokens)
                covered += sum(t in picked for t in centre_tokens)
            if len(boxes) == 0:
                continue
            predicted = codes_to_boxes(out.layer_codes[-1, 0]).double().numpy()
            distance = np.linalg.norm(predicted[None, :, :2] - boxes[:, None, :2], axis=-1)
            nearest = predicted[distance.argmin(1)]
            distances += list(np.hypot(boxes[:, 0], boxes[:, 1]))
            errors["centre m"] += list(distance.min(1))
            errors["yaw rad"] += list(np.abs(np.angle(np.exp(1j * (boxes[:, 6] - nearest[:, 6])))))
            errors["length m"] += list(np.abs(boxes[:, 3] - nearest[:, 3]))
            errors["width m"] += list(np.abs(boxes[:, 4] - nearest[:, 4]))
            errors["IoU"] += list(np.diag(bev_iou(boxes, nearest)))
    fmt = lambda ap: " / ".join(f"{ap[t]:.3f}" for t in (0.3, 0.5, 0.7))  # noqa: E731
    print(f"{args.data}: {len(errors['IoU'])} vehicles in {len(range(0, len(store), args.every))} frames")
    print(f"AP@0.3/0.5/0.7 queries      {fmt(queries.ap())}")
    if cells:
        print(f"AP@0.3/0.5/0.7 dense boxes  {fmt(dense.ap())}")
        print(f"vehicles whose centre token got a query: {covered / cells:.3f}")
    print("nearest query to each vehicle (median / p80):")
    for name, values in errors.items():
        print(f"  {name:<9} {np.median(values):.2f} / {np.percentile(values, 80):.2f}")
    print("by distance from the sensor: vehicles, median IoU, share with IoU >= 0.7, median centre error")
    far, iou, centre = np.array(distances), np.array(errors["IoU"]), np.array(errors["centre m"])
    for low, high in BANDS_M:
        band = (far >= low) & (far < high)
        if band.any():
            print(f"  {low:>2.0f}-{high:<4.0f} m  {band.sum():>5}  {np.median(iou[band]):.2f}  "
                  f"{(iou[band] >= 0.7).mean():.2f}  {np.median(centre[band]):.2f} m")


if __name__ == "__main__":
    main()
