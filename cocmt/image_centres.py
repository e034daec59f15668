"""Targets and losses of the camera detector's image centre head (cocmt/camera_detector.py).

Each vehicle a camera sees is a positive of that camera's token grid: its box centre,
projected, falls in one token, which should score 1 and regress the centre's offset
within the token (in tokens) and its log depth along the optical axis; the heat around it
falls off as a Gaussian of ``sigma_tokens`` (CenterNet's target, as the BEV centre head's
in :mod:`cocmt.losses`). Which vehicles a camera sees is given (``visible``: in a dataset,
from the render's labels), so a hidden car is no positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from cocmt.losses import centre_focal_loss

NEAR_M = 0.5        # centres nearer the image plane than this are nobody's positive
DENSE_COVER = 0.25  # a token is a vehicle's dense positive when this share of its pixels show it


@dataclass(frozen=True)
class ImageCentreTargets:
    """``heat`` (C, h, w) in [0, 1]; P positives: ``camera``, ``row``, ``col`` (P,) long,
    ``offset`` (P, 2) of the centre from its token's centre, in tokens (x, y), ``log_depth`` (P,);
    ``dense`` (N, 3) long (camera, row, col) of the N tokens the vehicles cover and
    ``dense_place`` (N, 3) their offsets to the centre (tokens) and log depths,
    ``dense_weight`` (N,) summing to 1, each vehicle's view weighed alike however many
    tokens it covers (none without ``owners``)."""

    heat: Tensor
    camera: Tensor
    row: Tensor
    col: Tensor
    offset: Tensor
    log_depth: Tensor
    dense: Tensor
    dense_place: Tensor
    dense_weight: Tensor


def project_centres(centres: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> tuple[Tensor, Tensor]:
    """(M, 3) sensor-frame points -> (C, M, 2) pixels and (C, M) depths along each optical axis."""
    rot, shift = cam_to_sensor[:, :3, :3], cam_to_sensor[:, :3, 3]                # (C, 3, 3), (C, 3)
    cam = torch.einsum("cji,cmj->cmi", rot, centres[None] - shift[:, None])        # R^T (p - t): (C, M, 3)
    depth = cam[..., 2]
    z = depth.clamp(min=1e-6)[..., None]
    pix = torch.einsum("cij,cmj->cmi", intrinsics, cam / z)[..., :2]               # (C, M, 2)
    return pix, depth


def image_centre_targets(centres: Tensor, visible: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor,
                         *, height: int, width: int, stride: int, sigma_tokens: float = 1.0,
                         owners: Tensor | None = None) -> ImageCentreTargets:
    """Targets of C cameras' (h, w) token grids for M vehicle ``centres`` (M, 3, sensor
    frame), ``visible`` (M, C) bool: which camera sees which vehicle; ``owners`` (C, H, W)
    the vehicle (0..M-1) each pixel shows, -1 for none."""
    c = len(intrinsics)
    pix, depth = project_centres(centres.float(), intrinsics.float(), cam_to_sensor.float())
    tok = pix / stride                                                              # (C, M, 2) in tokens
    col, row = tok[..., 0].floor().long(), tok[..., 1].floor().long()
    ok = visible.T.bool() & (depth > NEAR_M) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    heat = torch.zeros(c, height, width)
    gx = torch.arange(width, dtype=torch.float32) + 0.5
    gy = torch.arange(height, dtype=torch.float32) + 0.5
    cams, objs = torch.nonzero(ok, as_tuple=True)
    for cam in range(c):
        mine = objs[cams == cam]
        if len(mine):
            t = tok[cam, mine]                                                      # (P_c, 2)
            d2 = (gx[None, None, :] - t[:, 0, None, None]) ** 2 + (gy[None, :, None] - t[:, 1, None, None]) ** 2
            heat[cam] = torch.exp(-d2 / (2.0 * sigma_tokens ** 2)).amax(0)
    heat[cams, row[cams, objs], col[cams, objs]] = 1.0
    offset = tok[cams, objs] - torch.stack([col[cams, objs], row[cams, objs]], -1).float() - 0.5
    dense = torch.zeros(0, 3, dtype=torch.long)
    dense_place = torch.zeros(0, 3)
    dense_weight = torch.zeros(0)
    if owners is not None:
        dense, owner = _covered_tokens(owners, len(centres), height=height, width=width, stride=stride)
        good = ok[dense[:, 0], owner]                                               # the owner is a positive there
        dense, owner = dense[good], owner[good]
        cell = dense[:, [2, 1]].float() + 0.5                                       # (N, 2) token centre, x then y
        dense_place = torch.cat([tok[dense[:, 0], owner] - cell, depth[dense[:, 0], owner].log()[:, None]], -1)
        _, view, tokens = torch.unique(dense[:, 0] * len(centres) + owner, return_inverse=True, return_counts=True)
        dense_weight = 1.0 / (tokens[view].float() * len(tokens))
    return ImageCentreTargets(heat=heat, camera=cams, row=row[cams, objs], col=col[cams, objs],
                              offset=offset, log_depth=depth[cams, objs].log(), dense=dense,
                              dense_place=dense_place, dense_weight=dense_weight)


def _covered_tokens(owners: Tensor, vehicles: int, *, height: int, width: int, stride: int
                    ) -> tuple[Tensor, Tensor]:
    """(N, 3) (camera, row, col) of the tokens whose pixels show one vehicle for at least
    DENSE_COVER of them (the most shown one), and (N,) which vehicle."""
    c = owners.shape[0]
    if vehicles == 0:
        return torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    assert owners.shape[1:] == (height * stride, width * stride), (owners.shape, height, width, stride)
    blocks = owners.long().view(c, height, stride, width, stride).permute(0, 1, 3, 2, 4).reshape(-1, stride * stride)
    counts = torch.zeros(len(blocks), vehicles + 1, dtype=torch.long)
    counts.scatter_add_(1, (blocks + 1).clamp(min=0), torch.ones_like(blocks))     # column 0: no vehicle
    best, owner = counts[:, 1:].max(1)
    hit = torch.nonzero(best >= DENSE_COVER * stride * stride, as_tuple=True)[0]
    cam, rest = torch.div(hit, height * width, rounding_mode="floor"), hit % (height * width)
    return torch.stack([cam, rest // width, rest % width], -1), owner[hit]


def image_centre_loss(heat_logits: Tensor, place: Tensor, targets: ImageCentreTargets, *,
                      alpha: float = 2.0, beta: float = 4.0) -> tuple[Tensor, Tensor]:
    """(heat, place) losses of one agent: CenterNet's penalty-reduced focal loss on the
    (C, h, w) logits, and the L1 of the (C, h, w, 3) offsets and log depth at the positives,
    normalised by the positive count, plus its weighted mean over the dense positives."""
    heat = centre_focal_loss(heat_logits, targets.heat.to(heat_logits.device), alpha=alpha, beta=beta)
    chosen = place[targets.camera, targets.row, targets.col]                        # (P, 3)
    wanted = torch.cat([targets.offset, targets.log_depth[:, None]], -1).to(place.device)
    loss = (chosen - wanted).abs().sum() / max(int((targets.heat == 1.0).sum()), 1)
    if len(targets.dense):
        d = targets.dense.to(place.device)
        covered = place[d[:, 0], d[:, 1], d[:, 2]]                                  # (N, 3)
        error = (covered - targets.dense_place.to(place.device)).abs().sum(-1)
        loss = loss + (error * targets.dense_weight.to(place.device)).sum()
    return heat, loss
