"""3-D position of image tokens (PETR, as CMT-C uses it), and lifting pixels to points.

An image token's position is its camera ray: the pixel at the token's centre, taken at
``bins`` depths, lands on ``bins`` points of the agent's sensor frame (the frame its
LiDAR would have, where its queries' boxes live). Normalised over the detection range
(x, y over +-range, z over [z_min, z_max], clamped to [0, 1]), the (bins x 3) points go
through an MLP 3K -> 2D -> D; the result is the token's key position, as the BEV token's
sine code is for CMT-L. Queries keep the BEV position code of their reference point
(:mod:`cocmt.position`), so attention learns which rays pass near a query.

Depths are spaced linear-increasing (LID, as PETR spaces them): bin k of K lies at
d_min + (d_max - d_min) k (k + 1) / (K (K + 1)), denser near the camera.

Cameras follow OpenCV's convention (x right, y down, z along the optical axis);
``cam_to_sensor`` (4, 4) maps a camera's frame to the sensor frame; pixel (0, 0)'s centre
is at (0.5, 0.5).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def lid_depths(bins: int, depth_min_m: float, depth_max_m: float) -> Tensor:
    """(bins,) depths in metres, denser near the camera."""
    k = torch.arange(bins, dtype=torch.float32)
    return depth_min_m + (depth_max_m - depth_min_m) * k * (k + 1) / (bins * (bins + 1))


def pixel_rays(pixels: Tensor, intrinsics: Tensor) -> Tensor:
    """(..., 2) pixel coordinates, (..., 3, 3) pinhole matrices -> (..., 3) rays with z = 1."""
    fx, fy = intrinsics[..., 0, 0], intrinsics[..., 1, 1]
    cx, cy = intrinsics[..., 0, 2], intrinsics[..., 1, 2]
    x = (pixels[..., 0] - cx) / fx
    y = (pixels[..., 1] - cy) / fy
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def lift(pixels: Tensor, depth: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> Tensor:
    """Pixels (..., 2) at depths (...) along the optical axis -> (..., 3) sensor-frame points."""
    cam = pixel_rays(pixels, intrinsics) * depth[..., None]                     # (..., 3)
    rot, shift = cam_to_sensor[..., :3, :3], cam_to_sensor[..., :3, 3]
    return (rot @ cam[..., None])[..., 0] + shift


def token_pixels(height: int, width: int, stride: int, device=None) -> Tensor:
    """(h, w, 2) pixel centres of an h x w token grid at ``stride``, row-major."""
    v = (torch.arange(height, dtype=torch.float32, device=device) + 0.5) * stride
    u = (torch.arange(width, dtype=torch.float32, device=device) + 0.5) * stride
    gv, gu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([gu, gv], dim=-1)


class CameraPositionEmbedding(nn.Module):
    """Token rays -> (B, C x h x w, D) key positions."""

    def __init__(self, *, width: int, bins: int, depth_min_m: float, depth_max_m: float,
                 range_xy_m: float, z_min_m: float, z_max_m: float):
        super().__init__()
        self.register_buffer("depths", lid_depths(bins, depth_min_m, depth_max_m), persistent=False)
        self.register_buffer("low", torch.tensor([-range_xy_m, -range_xy_m, z_min_m]), persistent=False)
        self.register_buffer("span", torch.tensor([2 * range_xy_m, 2 * range_xy_m, z_max_m - z_min_m]),
                             persistent=False)
        self.mlp = nn.Sequential(nn.Linear(3 * bins, 2 * width), nn.ReLU(inplace=True),
                                 nn.Linear(2 * width, width))

    def points(self, pixels: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> Tensor:
        """(h, w, 2) token pixels, (B, C, 3, 3), (B, C, 4, 4) -> (B, C, h, w, K, 3) normalised."""
        b, c = intrinsics.shape[:2]
        k = len(self.depths)
        pix = pixels[None, None, :, :, None, :]                                 # (1, 1, h, w, 1, 2)
        depth = self.depths.view(1, 1, 1, 1, k)                                  # (1, 1, 1, 1, K)
        pts = lift(pix.expand(b, c, *pixels.shape[:2], k, 2), depth.expand(b, c, *pixels.shape[:2], k),
                   intrinsics[:, :, None, None, None], cam_to_sensor[:, :, None, None, None])
        return ((pts - self.low) / self.span).clamp(0.0, 1.0)                   # (B, C, h, w, K, 3)

    def forward(self, pixels: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> Tensor:
        pts = self.points(pixels, intrinsics, cam_to_sensor)
        return self.mlp(pts.flatten(-2)).flatten(1, 3)                          # (B, C*h*w, D)
