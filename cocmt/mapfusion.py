"""Feature-map intermediate fusion: agents' BEV maps placed in the ego's frame, fused per cell.

The baselines CoCMT's paper compares its bandwidth with send the map itself: every
agent's BEV tokens (D channels on the 32 x 32 grid of stage 1, 3.2 m cells). Per frame:

* a CAV computes its map from its cloud turned to the ego's heading (from the ego's
  pose, which V2X stations hear in its beacons) before the BEV stage (:func:`turned_to`),
  centred on its own sensor; OpenCOOD likewise projects every CAV's cloud into the ego
  frame before the backbone (``proj_first``). On 3.2 m cells a car is one or two cells,
  so its heading and its offset from the cell centre live in the channels: a map made
  in the sender's own frame and turned at the ego keeps saying them in the sender's
  frame. Measured on validation seed 100 (``benchmarks/bench_map_frames.py``, 20
  frames): stage 1's layers on a CAV's sensor-frame map warped into the ego frame placed
  boxes a median 0.75 m from their cars where the two frames share a heading and
  2.2-2.9 m where they differ by 90-180 deg (AP@0.3 0.010, against 0.657 for the same
  CAV's boxes moved by the pose). Maps turned to the world's axes instead (the same for
  every receiver) cost the ego's own map: its AP@0.3 alone fell from 0.586 to 0.431 (the
  detector never saw its scenes turned beyond +-45 deg). The ego's own map is its
  stage-1 map;
* each received map is warped into the ego's grid by the shift between the two sensors
  (an affine resampling, bilinear, as OpenCOOD warps; :func:`map_transform`, then
  :func:`warp_maps`); a cell a map does not hold (outside the sender's grid, or never
  received) is *absent*, never a zero feature;
* AttFuse (OPV2V's attentive fusion): at every cell the ego's feature attends over the
  features the agents hold there (scaled dot-product; the ego's row of the agents'
  self-attention), so a cell only the ego holds keeps the ego's feature. OpenCOOD's
  AttFuse has no projections and trains the backbone with it; here the backbone is the
  shared detector's, frozen, so the query and key pass 1x1 projections that start as
  the identity (plain AttFuse at the start) and learn what to compare;
* the fused map runs through detection layers of the detector's kind (centre head,
  decoder, heads, point refinement on the ego's own points), a copy of the trained
  detector's fine-tuned on fused maps. The senders' maps come from the shared detector's BEV stage, so the comparison
  is about the message, not the detector.

A map can travel compressed: a 1x1 conv encoder at the sender (D -> D / ratio channels),
its decoder at the ego, as OpenCOOD's compression option (:class:`MapCompressor`).
Where2comm-style sparse sharing sends only the cells its sender's centre heatmap rates
highest (:func:`confident_cells`); the ego sees the others as absent.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import Tensor, nn

from cocmt.detector import CMTDetector, DetectorOutput
from cocmt.pillars import collate_points


def yaw_of(pose: np.ndarray) -> float:
    """The heading of a sensor -> world pose (rotation about z), radians."""
    return math.atan2(pose[1][0], pose[0][0])


def turn(yaw: float) -> np.ndarray:
    """(4, 4) the rotation by ``yaw`` about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def turned_to(points: Tensor, sender_pose: np.ndarray, ego_pose: np.ndarray) -> Tensor:
    """(P, 4) a sender's points in its sensor frame, turned to the ego's heading (x, y
    rotated by the sender's yaw less the ego's; z and intensity as they were: roads are
    flat enough that roll and pitch stay): the cloud its map is made of."""
    angle = yaw_of(sender_pose) - yaw_of(ego_pose)
    if angle == 0.0:
        return points
    rotation = torch.as_tensor(turn(angle)[:2, :2], dtype=points.dtype)
    return torch.cat([points[:, :2] @ rotation.T, points[:, 2:]], dim=1)


def map_transform(sender_pose: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """(4, 4) a sender's map frame (its sensor, the ego's axes) -> the ego's sensor frame:
    the shift between the two sensors, in the ego's axes."""
    out = np.eye(4)
    shift = np.asarray(sender_pose)[:2, 3] - np.asarray(ego_pose)[:2, 3]
    out[:2, 3] = turn(-yaw_of(ego_pose))[:2, :2] @ shift
    return out


@torch.no_grad()
def bev_maps(detector: CMTDetector, clouds: list[Tensor]) -> tuple[Tensor, Tensor]:
    """Every cloud's BEV map (A, C, S, S) and centre logits (A, S, S), what a sender
    computes before its decoder, in one batched pass on the detector's device."""
    points, batch_index, count = collate_points(clouds)
    device = detector.token_xy.device
    tokens = detector.bev_tokens(points.to(device), batch_index.to(device), count)
    heat, _ = detector.centre(tokens.flatten(2).transpose(1, 2))
    return tokens, heat


def cell_centres(side: int, range_m: float) -> Tensor:
    """(side, side, 2) x, y of every cell's centre (row = y, column = x), metres."""
    centres = (torch.arange(side, dtype=torch.float32) + 0.5) * (2.0 * range_m / side) - range_m
    gy, gx = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


def warp_maps(maps: Tensor, present: Tensor, transforms: Tensor, range_m: float
              ) -> tuple[Tensor, Tensor]:
    """``maps`` (N, C, S, S), each in its sender's frame, with ``present`` (N, S, S) the
    cells it holds, into the ego's grid: ``transforms`` (N, 4, 4) sender -> ego (only x,
    y and the rotation about z are used: the grids are planes). Returns the warped maps
    and the cells each holds there: a cell is held where more than half of its bilinear
    weight falls on held cells, and its feature is the weighted mean of those."""
    n, c, s, _ = maps.shape
    ego_xy = cell_centres(s, range_m).to(maps)                        # (S, S, 2)
    rotation, shift = transforms[:, :2, :2], transforms[:, :2, 3]      # sender -> ego
    # source = R^T (p - t): the ego cell's centre in the sender's frame
    source = torch.einsum("nji,nhwj->nhwi", rotation, ego_xy[None] - shift[:, None, None, :]
                          ) if n else ego_xy.new_zeros(0, s, s, 2)
    grid = source / range_m                                           # [-1, 1] on the grid
    held = present.to(maps.dtype)[:, None]                            # (N, 1, S, S)
    sampled = nn.functional.grid_sample(torch.cat([maps * held, held], dim=1), grid,
                                        mode="bilinear", padding_mode="zeros", align_corners=False)
    weight = sampled[:, c:]                                           # (N, 1, S, S)
    now_held = weight[:, 0] > 0.5
    warped = torch.where(now_held[:, None], sampled[:, :c] / weight.clamp_min(1e-6), 0.0)
    return warped, now_held


def attention_fuse(maps: Tensor, present: Tensor, queries: Tensor | None = None,
                   keys: Tensor | None = None) -> Tensor:
    """AttFuse: ``maps`` (B, L, C, S, S) in the ego frame (agent 0 the ego), ``present``
    (B, L, S, S) -> (B, C, S, S). At each cell the ego's feature is the query over the
    features of the agents that hold the cell (keys = values = features, scale
    1 / sqrt(C)); ``queries`` / ``keys`` (same shape as ``maps``) replace the features on
    their side where given (projected ones). Where the ego does not hold a cell, the mean
    of those that do; where none does, zero."""
    b, l, c, s, _ = maps.shape
    x = maps.flatten(3).permute(0, 3, 1, 2)                           # (B, T, L, C)
    q = x if queries is None else queries.flatten(3).permute(0, 3, 1, 2)
    k = x if keys is None else keys.flatten(3).permute(0, 3, 1, 2)
    held = present.flatten(2).transpose(1, 2)                         # (B, T, L)
    scores = (q[:, :, :1] @ k.transpose(2, 3)) / math.sqrt(c)         # (B, T, 1, L)
    scores = torch.where(held[:, :, None], scores, -torch.inf)
    ego = held[..., :1, None]                                         # (B, T, 1, 1)
    # the ego lacks the cell: a plain mean of the holders (a query of zeros)
    scores = torch.where(ego, scores, torch.where(held[:, :, None], 0.0, -torch.inf))
    weights = torch.softmax(scores, dim=-1).nan_to_num(0.0)           # rows with no holder: 0
    fused = (weights @ x)[:, :, 0]                                    # (B, T, C)
    return fused.transpose(1, 2).reshape(b, c, s, s)


def confident_cells(heatmap: Tensor, count: int) -> Tensor:
    """The ``count`` cells of one map its sender rates likeliest to hold an object
    centre (``heatmap`` (S, S) logits, stage 1's centre head), as flat indices
    (row-major), best first; ties by index."""
    flat = heatmap.flatten()
    count = max(0, min(int(count), flat.numel()))
    order = torch.argsort(-flat, stable=True)
    return order[:count]


def identity_conv(conv: nn.Conv2d) -> None:
    """A square 1x1 conv set to the identity (no bias)."""
    with torch.no_grad():
        conv.weight.copy_(torch.eye(conv.out_channels)[..., None, None])
        if conv.bias is not None:
            conv.bias.zero_()


class MapCompressor(nn.Module):
    """OpenCOOD's compression of a map for the air: a 1x1 conv encoder D -> D / ratio at
    the sender, a decoder back to D at the ego (1x1 conv, ReLU, 1x1 conv, ReLU: the
    backbone's maps are ReLU outputs, never negative)."""

    def __init__(self, channels: int, ratio: int):
        super().__init__()
        if ratio < 1 or channels % ratio:
            raise ValueError(f"a compression ratio must divide the {channels} channels, got {ratio}")
        self.ratio = ratio
        self.encoder = nn.Conv2d(channels, channels // ratio, 1)
        self.decoder = nn.Sequential(nn.Conv2d(channels // ratio, channels, 1), nn.ReLU(),
                                     nn.Conv2d(channels, channels, 1), nn.ReLU())

    def encode(self, maps: Tensor) -> Tensor:
        return self.encoder(maps)

    def decode(self, codes: Tensor) -> Tensor:
        return self.decoder(codes)


class MapFusion(nn.Module):
    """Detection on fused BEV maps: ``detection`` holds the detector's layers after its
    BEV stage (the BEV stage itself stays the shared detector's), ``compressors`` one
    :class:`MapCompressor` per ratio (keys ``x4``, ``x16``, ...)."""

    def __init__(self, detector: CMTDetector, range_m: float, ratios: tuple[int, ...] = ()):
        super().__init__()
        detection = copy.deepcopy(detector)
        del detection.pillars, detection.backbone          # the shared detector's, not stored
        self.detection = detection
        self.range_m = range_m
        channels = detector.backbone.out_channels
        self.query = nn.Conv2d(channels, channels, 1, bias=False)
        self.key = nn.Conv2d(channels, channels, 1, bias=False)
        self.compressors = nn.ModuleDict({f"x{r}": MapCompressor(channels, r) for r in ratios})

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        identity_conv(self.query)        # plain AttFuse at the start
        identity_conv(self.key)

    @property
    def ratios(self) -> tuple[int, ...]:
        return tuple(c.ratio for c in self.compressors.values())

    def compressor(self, ratio: int) -> MapCompressor:
        key = f"x{ratio}"
        if key not in self.compressors:
            raise ValueError(f"no compressor for ratio {ratio} (these weights have "
                             f"{', '.join(self.compressors) or 'none'})")
        return self.compressors[key]

    def start_from(self, detector: CMTDetector) -> None:
        """The detection layers <- ``detector``'s (the trained ones, before fine-tuning)."""
        own = {k: v for k, v in detector.state_dict().items()
               if not k.startswith(("pillars.", "backbone."))}
        self.detection.load_state_dict(own)

    def fuse(self, maps: Tensor, present: Tensor, transforms: Tensor) -> Tensor:
        """B frames of L agents' maps (B, L, C, S, S) in their own frames, ``present``
        (B, L, S, S), ``transforms`` (B, L, 4, 4) agent -> ego (the ego's identity) ->
        the fused (B, C, S, S) in the ego frame. The ego's own map is not warped."""
        b, l = maps.shape[:2]
        warped, held = warp_maps(maps[:, 1:].flatten(0, 1), present[:, 1:].flatten(0, 1),
                                 transforms[:, 1:].flatten(0, 1), self.range_m)
        warped = torch.cat([maps[:, :1], warped.view(b, l - 1, *maps.shape[2:])], dim=1)
        held = torch.cat([present[:, :1], held.view(b, l - 1, *present.shape[2:])], dim=1)
        flat = warped.flatten(0, 1)
        queries = self.query(flat).view_as(warped)
        keys = self.key(flat).view_as(warped)
        return attention_fuse(warped, held, queries, keys)

    def forward(self, maps: Tensor, present: Tensor, transforms: Tensor, points: Tensor,
                batch_index: Tensor) -> DetectorOutput:
        """Fused maps -> detections in each ego's frame (``points`` packed, the egos' own
        clouds, for the point refinement)."""
        return self.detection.decode(self.fuse(maps, present, transforms), points, batch_index)
