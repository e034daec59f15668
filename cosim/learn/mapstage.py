"""Stage 3 of ``cosim train``: the feature-map baselines (:mod:`cocmt.mapfusion`).

The detector stays frozen: its BEV stage makes every agent's map (turned to the ego's
heading) and its centre head rates the cells, as a sender's does in a run. Two parts train, one per run:

* ``detection``: the detection layers on fused maps (warped, AttFuse), against the
  union of every agent's objects in the ego frame, with the losses of stage 1 (set
  loss per decoder layer, centre heatmap, dense boxes). A CAV's map arrives whole,
  as a where2comm selection (its sender's likeliest cells, a share drawn per map) or
  with cells lost at random, so one set of weights fuses full, sparse and damaged maps;
* ``compressors``: each ratio's encoder and decoder, to reproduce the maps they
  compress (mean squared error over the CAVs' maps), the detection layers untouched.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from cocmt.evaluate import APAccumulator
from cocmt.losses import SetLoss, dense_box_loss, heatmap_loss
from cocmt.mapfusion import bev_maps, confident_cells, map_transform, turned_to
from cocmt.model import CoCMT
from cocmt.pillars import collate_points
from cocmt.postprocess import drop_own_box
from cosim.learn.frames import FrameStore, FrameSample, flip_frame, stage2_sample

# What a CAV's map is in a detection step: whole, sparse (where2comm) or damaged.
SPARSE_SHARE = 0.4          # of the maps: the sender's top cells, a share in [0.01, 1]
DAMAGED_SHARE = 0.2         # of the maps: each cell lost with a probability in [0, 0.5]


@dataclass(frozen=True)
class MapSample:
    maps: torch.Tensor          # (L, C, S, S) every agent's BEV map, turned to the ego's heading
    heat: torch.Tensor          # (L, S, S) each agent's centre logits
    transforms: torch.Tensor    # (L, 4, 4) agent's map frame -> the ego's
    ego_points: torch.Tensor    # (P, 4) the ego's own cloud
    targets: torch.Tensor       # (G, 7) ego frame
    own_box: np.ndarray         # (7,)


def map_sample(model: CoCMT, sample: FrameSample) -> MapSample:
    ego = sample.poses[0]
    clouds = [turned_to(torch.from_numpy(c), p, ego) for c, p in zip(sample.clouds, sample.poses)]
    maps, heat = bev_maps(model.detector, clouds)
    transforms = torch.from_numpy(np.stack([map_transform(p, ego) for p in sample.poses])).float()
    return MapSample(maps, heat, transforms, clouds[0], torch.from_numpy(sample.targets).float(),
                     sample.own_box)


def held_cells(sample: MapSample, rng: np.random.Generator | None) -> torch.Tensor:
    """(L, S, S) the cells the ego holds of each map: its own all; with ``rng`` each CAV's
    whole, a where2comm selection or damaged (shares above), else whole."""
    agents, side = sample.heat.shape[0], sample.heat.shape[1]
    held = torch.ones(agents, side, side, dtype=torch.bool)
    if rng is None:
        return held
    for a in range(1, agents):
        draw = rng.random()
        if draw < SPARSE_SHARE:
            count = int(round(rng.uniform(0.01, 1.0) * side * side))
            row = torch.zeros(side * side, dtype=torch.bool)
            row[confident_cells(sample.heat[a], count)] = True
            held[a] = row.view(side, side)
        elif draw < SPARSE_SHARE + DAMAGED_SHARE:
            lost = rng.random((side, side)) < rng.uniform(0.0, 0.5)
            held[a] = torch.from_numpy(~lost)
    return held


def batch_inputs(samples: list[MapSample], held: list[torch.Tensor]):
    """Samples padded to the most agents: maps, held, transforms, packed ego points."""
    agents = max(s.maps.shape[0] for s in samples)
    c, side = samples[0].maps.shape[1], samples[0].maps.shape[2]
    maps = torch.zeros(len(samples), agents, c, side, side)
    present = torch.zeros(len(samples), agents, side, side, dtype=torch.bool)
    transforms = torch.eye(4).repeat(len(samples), agents, 1, 1)
    for b, (s, h) in enumerate(zip(samples, held)):
        n = s.maps.shape[0]
        maps[b, :n] = torch.where(h[:, None], s.maps, 0.0)
        present[b, :n] = h
        transforms[b, :n] = s.transforms
    points, batch_index, _ = collate_points([s.ego_points for s in samples])
    return maps, present, transforms, points, batch_index


def map_step(model: CoCMT, loss_fn: SetLoss, store: FrameStore, order: np.ndarray, part: str,
             augment: bool, rng: np.random.Generator) -> tuple[torch.Tensor, dict, int]:
    """One step of stage 3 on the frames ``order``: (loss, its parts, frames)."""
    range_m = model.config.range_xy_m
    samples = []
    for index in order:
        frame = store.frame(int(index))
        if augment and rng.random() < 0.5:
            frame = flip_frame(frame)
        samples.append(map_sample(model, stage2_sample(frame, range_m, model.config.max_agents)))
    if part == "compressors":
        cavs = torch.cat([s.maps[1:] for s in samples])
        if not len(cavs):
            cavs = torch.cat([s.maps for s in samples])
        losses = {name: torch.mean((c.decode(c.encode(cavs)) - cavs) ** 2)
                  for name, c in model.maps.compressors.items()}
        total = sum(losses.values())
        return total, {f"mse_{k}": float(v.detach()) for k, v in losses.items()}, len(samples)
    held = [held_cells(s, rng) for s in samples]
    out = model.maps(*batch_inputs(samples, held))
    targets = [s.targets for s in samples]
    terms = loss_fn(out.layer_codes, out.layer_logits, targets)
    heat = heatmap_loss(out.heatmap, targets, range_xy_m=range_m)
    dense = dense_box_loss(out.dense_codes, targets, range_xy_m=range_m)
    total = terms.total + model.config.heatmap_weight * heat + loss_fn.reg_weight * dense
    return total, {"cls": terms.cls[-1], "reg": terms.reg[-1], "heatmap": float(heat.detach()),
                   "dense": float(dense.detach())}, len(samples)


@torch.no_grad()
def validate_maps(model: CoCMT, store: FrameStore, frames: int) -> dict[float, float]:
    """AP of the ego's detections on fused full maps of every agent (or, with
    compressors, of the first ratio's decoded CAV maps), its own box dropped."""
    model.eval()
    acc = APAccumulator()
    compressor = next(iter(model.maps.compressors.values()), None)
    for index in np.linspace(0, len(store) - 1, min(frames, len(store))).astype(int):
        sample = stage2_sample(store.frame(int(index)), model.config.range_xy_m,
                               model.config.max_agents, targets="all")
        s = map_sample(model, sample)
        if compressor is not None and len(s.maps) > 1:
            maps = torch.cat([s.maps[:1], compressor.decode(compressor.encode(s.maps[1:]))])
            s = dataclasses.replace(s, maps=maps)
        out = model.maps(*batch_inputs([s], [held_cells(s, None)]))
        boxes, scores = model.single_boxes(out, 0)    # the ego's frame: the fused map's
        acc.add(*drop_own_box(boxes, scores, sample.own_box), sample.targets)
    return acc.ap()
