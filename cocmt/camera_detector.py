"""Stage 1 for camera agents (CMT-C): an agent's C images -> queries, centres, scores.

The image backbone (:mod:`cocmt.image_backbone`) turns each camera's image into tokens at
stride 8; each token's key position is its camera ray in the agent's sensor frame
(:mod:`cocmt.camera_position`, PETR's 3-D position embedding). The decoder, its heads and
the query width are CMT-L's, so a camera agent's message is the same QueryMessage as a
LiDAR agent's, in the same sensor frame (the one a roof LiDAR would have), and enters the
same fusion.

Queries start where the LiDAR detector's do, on the objects: an image centre head scores
every token for holding a vehicle's projected centre and regresses that centre's pixel
offset within the token and its depth along the optical axis; the Q best tokens over all
cameras are lifted to sensor-frame points (their reference points) and lend their token
features as content (2-D-guided queries, as MV2D and Far3D start theirs). Learned
reference points (the paper's) converge far more slowly on a CPU budget, as they did for
CMT-L (:mod:`cocmt.config`, ``query_init``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import Tensor, nn

from cocmt.camera_position import CameraPositionEmbedding, lift, token_pixels
from cocmt.config import ModelConfig
from cocmt.decoder import TransformerDecoder
from cocmt.detector import DetectorOutput, decode_queries
from cocmt.heads import CLASS_BIAS_INIT, build_heads, normalise_centres
from cocmt.image_backbone import STRIDE, ImageBackbone
from cocmt.init import seeded_build
from cocmt.position import PositionEmbedding

# Image normalisation: mean and spread of the rendered scenes' colours, roughly.
PIXEL_MEAN, PIXEL_STD = 0.45, 0.25
DEPTH_PRIOR_M = 20.0   # where a token's depth starts: a typical vehicle distance


class ImageCentreHead(nn.Module):
    """Tokens (B, T, D) and their ray codes (B, T, D) -> centre logits (B, T) and (B, T, 3):
    the centre's offset from the token (in tokens, x then y) and its log depth (metres along
    the optical axis). The ray code enters through a linear map that starts at zero: a
    convolution cannot tell which image row it is on, and on flat ground the row of a car's
    wheels is most of what says how far it is."""

    def __init__(self, *, width: int, hidden: int):
        super().__init__()
        self.ray = nn.Linear(width, width)
        self.heat = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))
        self.place = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3))

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.heat[-1].bias.fill_(CLASS_BIAS_INIT)
            self.ray.weight.zero_()
            self.ray.bias.zero_()
            self.place[-1].weight.zero_()
            self.place[-1].bias.copy_(torch.tensor([0.0, 0.0, math.log(DEPTH_PRIOR_M)]))

    def forward(self, memory: Tensor, rays: Tensor) -> tuple[Tensor, Tensor]:
        x = memory + self.ray(rays)
        return self.heat(x)[..., 0], self.place(x)


class CMTCamera(nn.Module):
    def __init__(self, *, range_xy_m: float, z_min_m: float, z_max_m: float,
                 channels: tuple[int, int, int, int], layers: tuple[int, int, int], width: int,
                 num_queries: int, decoder_layers: int, heads: int, ffn_dim: int, dropout: float,
                 attention_dropout: float, head_hidden: int, num_logits: int, classification: str,
                 depth_bins: int, depth_max_m: float, score: str = "decoder"):
        super().__init__()
        self.classification = classification
        self.score = score
        self.num_queries = num_queries
        self.range_kwargs = dict(range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m)
        self.backbone = ImageBackbone(channels=channels, layers=layers, out_channels=width)
        self.key_position = CameraPositionEmbedding(width=width, bins=depth_bins, depth_min_m=1.0,
                                                    depth_max_m=depth_max_m, **self.range_kwargs)
        self.query_position = PositionEmbedding(width)
        self.centre = ImageCentreHead(width=width, hidden=head_hidden)
        self.decoder = TransformerDecoder(width=width, heads=heads, ffn_dim=ffn_dim, dropout=dropout,
                                          attention_dropout=attention_dropout, layers=decoder_layers)
        self.heads = build_heads(decoder_layers, width=width, hidden=head_hidden, num_logits=num_logits,
                                 softmax=classification == "softmax", **self.range_kwargs)

    @property
    def last_head(self):
        return self.heads[-1]

    def forward(self, images: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> DetectorOutput:
        """``images`` (B, C, H, W, 3) uint8 (or float in [0, 1]), ``intrinsics`` (B, C, 3, 3),
        ``cam_to_sensor`` (B, C, 4, 4): B agents' C cameras each."""
        b, c, h, w, _ = images.shape
        assert intrinsics.shape == (b, c, 3, 3) and cam_to_sensor.shape == (b, c, 4, 4), \
            (images.shape, intrinsics.shape, cam_to_sensor.shape)
        device = self.query_position.mlp[0].weight.device
        x = images.to(device)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        x = (x.permute(0, 1, 4, 2, 3).flatten(0, 1) - PIXEL_MEAN) / PIXEL_STD   # (B*C, 3, H, W)
        feats = self.backbone(x)                                                # (B*C, D, h', w')
        d, hp, wp = feats.shape[1:]
        memory = feats.view(b, c, d, hp, wp).permute(0, 1, 3, 4, 2).reshape(b, c * hp * wp, d)  # (B, T, D)
        intrinsics = intrinsics.to(device, torch.float32)
        cam_to_sensor = cam_to_sensor.to(device, torch.float32)
        pixels = token_pixels(hp, wp, STRIDE, device)                           # (h', w', 2)
        memory_pos = self.key_position(pixels, intrinsics, cam_to_sensor)       # (B, T, D)
        heat, place = self.centre(memory, memory_pos)                           # (B, T), (B, T, 3)
        q = min(self.num_queries, heat.shape[1])
        with torch.no_grad():
            top = heat.topk(q, dim=1).indices                                   # (B, Q) token indices
            centres = lift_tokens(top, place, pixels, intrinsics, cam_to_sensor)    # (B, Q, 3) sensor frame
            reference = normalise_centres(centres, **self.range_kwargs)         # (B, Q, 3) in [0, 1]
        content = torch.gather(memory, 1, top[..., None].expand(-1, -1, d))     # (B, Q, D)
        query_pos = self.query_position(reference[..., :2])                     # (B, Q, D)
        out = decode_queries(self, content, query_pos, memory, memory_pos, reference,
                             image_heat=heat.view(b, c, hp, wp), image_place=place.view(b, c, hp, wp, 3))
        if self.score == "centre":
            out = replace(out, scores=torch.gather(heat, 1, top).sigmoid())
        return out


def lift_tokens(top: Tensor, place: Tensor, pixels: Tensor, intrinsics: Tensor,
                cam_to_sensor: Tensor) -> Tensor:
    """The centres that tokens ``top`` (B, Q) of C cameras' (h, w) grids place, lifted to
    (B, Q, 3) sensor-frame points: ``place`` (B, C*h*w, 3) the centre head's offsets and log
    depths, ``pixels`` (h, w, 2) the token centres, ``intrinsics`` (B, C, 3, 3),
    ``cam_to_sensor`` (B, C, 4, 4)."""
    tokens = pixels.shape[0] * pixels.shape[1]
    cams = torch.div(top, tokens, rounding_mode="floor")                        # (B, Q) camera of each
    cell = pixels.reshape(-1, 2)[top % tokens]                                  # (B, Q, 2) pixel centres
    chosen = torch.gather(place, 1, top[..., None].expand(-1, -1, 3))           # (B, Q, 3)
    k_q = torch.gather(intrinsics, 1, cams[..., None, None].expand(-1, -1, 3, 3))
    t_q = torch.gather(cam_to_sensor, 1, cams[..., None, None].expand(-1, -1, 4, 4))
    return lift(cell + chosen[..., :2] * STRIDE, chosen[..., 2].exp(), k_q, t_q)


def build_camera_detector(cfg: ModelConfig, generator: torch.Generator | int | None = None) -> CMTCamera:
    return seeded_build(lambda: CMTCamera(
        range_xy_m=cfg.range_xy_m, z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m,
        channels=cfg.camera_channels, layers=cfg.camera_layers, width=cfg.width,
        num_queries=cfg.num_queries, decoder_layers=cfg.decoder_layers, heads=cfg.heads,
        ffn_dim=cfg.ffn_dim, dropout=cfg.dropout, attention_dropout=cfg.attention_dropout,
        head_hidden=cfg.head_hidden, num_logits=cfg.num_logits, classification=cfg.classification,
        depth_bins=cfg.depth_bins, depth_max_m=cfg.depth_max_m, score=cfg.camera_score), generator)
