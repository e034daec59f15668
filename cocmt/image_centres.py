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

NEAR_M = 0.5   # centres nearer the image plane than this are nobody's positive


@dataclass(frozen=True)
class ImageCentreTargets:
    """``heat`` (C, h, w) in [0, 1]; P positives: ``camera``, ``row``, ``col`` (P,) long,
    ``offset`` (P, 2) of the centre from its token's centre, in tokens (x, y), ``log_depth`` (P,)."""

    heat: Tensor
    camera: Tensor
    row: Tensor
    col: Tensor
    offset: Tensor
    log_depth: Tensor


def project_centres(centres: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> tuple[Tensor, Tensor]:
    """(M, 3) sensor-frame points -> (C, M, 2) pixels and (C, M) depths along each optical axis."""
    rot, shift = cam_to_sensor[:, :3, :3], cam_to_sensor[:, :3, 3]                # (C, 3, 3), (C, 3)
    cam = torch.einsum("cji,cmj->cmi", rot, centres[None] - shift[:, None])        # R^T (p - t): (C, M, 3)
    depth = cam[..., 2]
    z = depth.clamp(min=1e-6)[..., None]
    pix = torch.einsum("cij,cmj->cmi", intrinsics, cam / z)[..., :2]               # (C, M, 2)
    return pix, depth


def image_centre_targets(centres: Tensor, visible: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor,
                         *, height: int, width: int, stride: int, sigma_tokens: float = 1.0
                         ) -> ImageCentreTargets:
    """Targets of C cameras' (h, w) token grids for M vehicle ``centres`` (M, 3, sensor
    frame), ``visible`` (M, C) bool: which camera sees which vehicle."""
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
    return ImageCentreTargets(heat=heat, camera=cams, row=row[cams, objs], col=col[cams, objs],
                              offset=offset, log_depth=depth[cams, objs].log())


def image_centre_loss(heat_logits: Tensor, place: Tensor, targets: ImageCentreTargets, *,
                      alpha: float = 2.0, beta: float = 4.0) -> tuple[Tensor, Tensor]:
    """(heat, place) losses of one agent: CenterNet's penalty-reduced focal loss on the
    (C, h, w) logits, and the L1 of the (C, h, w, 3) offsets and log depth at the positives,
    each normalised by the positive count."""
    heat = centre_focal_loss(heat_logits, targets.heat.to(heat_logits.device), alpha=alpha, beta=beta)
    chosen = place[targets.camera, targets.row, targets.col]                        # (P, 3)
    wanted = torch.cat([targets.offset, targets.log_depth[:, None]], -1).to(place.device)
    return heat, (chosen - wanted).abs().sum() / max(int((targets.heat == 1.0).sum()), 1)
