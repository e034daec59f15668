"""Stage 1, the single-agent detector (CMT-L): point clouds -> queries, centres, scores.

One batched forward for all agents of a frame (or all frames of a training batch):
pillars -> BEV backbone -> tokens (B, T, D) with position codes -> decoder over Q
queries (learned reference points, or the centre head's Q hottest tokens with their
regressed centres) -> one head per decoder layer -> optionally a point refinement
(:mod:`cocmt.refine`) as the last layer. The last layer's query features, predicted
centres and foreground scores are what an agent shares.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from cocmt.backbone import BEVBackbone
from cocmt.config import ModelConfig
from cocmt.decoder import TransformerDecoder
from cocmt.dense import CentreHead
from cocmt.heads import build_heads, foreground_scores, normalise_centres
from cocmt.init import seeded_build
from cocmt.pillars import PillarEncoder, collate_points
from cocmt.position import PositionEmbedding, bev_cell_centres
from cocmt.refine import PointRefiner, build_refiner


@dataclass(frozen=True)
class DetectorOutput:
    """Per-layer predictions of B clouds, and what the last layer shares.

    ``layer_codes`` (layers, B, Q, 8) and ``layer_logits`` (layers, B, Q, C) feed the
    losses; ``queries`` (B, Q, D), ``centres`` (B, Q, 3, metres, sensor frame) and
    ``scores`` (B, Q, foreground probability) come from the last layer.
    """

    layer_codes: Tensor
    layer_logits: Tensor
    queries: Tensor
    centres: Tensor
    scores: Tensor
    heatmap: Tensor | None = None   # (B, h, w) token-cell centre logits (heatmap query init)
    dense_codes: Tensor | None = None  # (B, h, w, 8) each token's own box code (heatmap query init)
    tokens: Tensor | None = None    # (B, D, h, w) the BEV map the decoder attended to
    # Camera agents (cocmt/camera_detector.py): (B, C, h, w) image-token centre logits and
    # (B, C, h, w, 3) each token's centre offset (tokens) and log depth.
    image_heat: Tensor | None = None
    image_place: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.queries.shape[0]


def joined_outputs(a: DetectorOutput, row_a: int, b: DetectorOutput, row_b: int) -> DetectorOutput:
    """One agent's two detectors' last-layer predictions as one set of queries (B = 1):
    row ``row_a`` of ``a`` followed by row ``row_b`` of ``b``, in one sensor frame and one
    query space (CMT-L's and CMT-C's), so a top-k or an NMS ranks them together. Only the
    last decoder layer is kept (the detectors' depths may differ)."""
    def cat(x: Tensor, y: Tensor, dim: int) -> Tensor:
        return torch.cat([x, y], dim=dim)

    return DetectorOutput(
        layer_codes=cat(a.layer_codes[-1:, row_a:row_a + 1], b.layer_codes[-1:, row_b:row_b + 1], 2),
        layer_logits=cat(a.layer_logits[-1:, row_a:row_a + 1], b.layer_logits[-1:, row_b:row_b + 1], 2),
        queries=cat(a.queries[row_a:row_a + 1], b.queries[row_b:row_b + 1], 1),
        centres=cat(a.centres[row_a:row_a + 1], b.centres[row_b:row_b + 1], 1),
        scores=cat(a.scores[row_a:row_a + 1], b.scores[row_b:row_b + 1], 1))


class CMTDetector(nn.Module):
    def __init__(self, *, range_xy_m: float, z_min_m: float, z_max_m: float, pillar_m: float,
                 pillar_channels: int, backbone_layers: tuple[int, int, int],
                 backbone_channels: tuple[int, int, int], upsample_channels: int, width: int,
                 num_queries: int, decoder_layers: int, heads: int, ffn_dim: int, dropout: float,
                 attention_dropout: float,
                 head_hidden: int, num_logits: int, classification: str,
                 query_init: str = "learned", refine_points: int = 0):
        super().__init__()
        # Set by training that fits only the refiner: everything before it runs without
        # gradients (and costs only a forward pass).
        self.frozen_base = False
        self.classification = classification
        self.query_init = query_init
        self.pillars = PillarEncoder(range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m,
                                     pillar_m=pillar_m, channels=pillar_channels)
        self.backbone = BEVBackbone(in_channels=pillar_channels, layers=backbone_layers,
                                    channels=backbone_channels, upsample_channels=upsample_channels,
                                    out_channels=width)
        self.position = PositionEmbedding(width)
        tokens = self.pillars.grid // 4
        self.register_buffer("token_xy", bev_cell_centres(tokens, tokens), persistent=False)  # (T, 2)
        self.num_queries = num_queries
        if query_init == "learned":
            self.reference = nn.Parameter(torch.empty(num_queries, 3))  # (Q, 3) in [0, 1]
        self.range_kwargs = dict(range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m)
        if query_init == "heatmap":
            # A centre heatmap over the BEV tokens picks each cloud's Q queries (the top
            # cells) with their token features as content, as TransFusion-L does, and each
            # token's regressed box centre as the reference; learned references (CMT)
            # converge far slower.
            self.centre = CentreHead(width=width, hidden=head_hidden, side=tokens, range_xy_m=range_xy_m)
        self.decoder = TransformerDecoder(width=width, heads=heads, ffn_dim=ffn_dim, dropout=dropout,
                                          attention_dropout=attention_dropout,
                                          layers=decoder_layers)
        self.heads = build_heads(decoder_layers, width=width, hidden=head_hidden, num_logits=num_logits,
                                 range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m,
                                 softmax=classification == "softmax")
        self.refiner: PointRefiner | None = None
        if refine_points:
            self.refiner = build_refiner(width=width, points=refine_points, hidden=head_hidden,
                                         num_logits=num_logits, softmax=classification == "softmax",
                                         **self.range_kwargs)

    @property
    def last_head(self):
        """The head that reads boxes from the shared query features (stage 2's warm start)."""
        return self.heads[-1] if self.refiner is None else self.refiner.head

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        if self.query_init == "learned":
            with torch.no_grad():
                self.reference.uniform_(0.0, 1.0, generator=generator)

    def forward(self, clouds: Sequence[Tensor | np.ndarray]) -> DetectorOutput:
        """B point clouds, each (P_i, 4) x, y, z, intensity in its own sensor frame."""
        points, batch_index, batch_size = collate_points(clouds)
        device = self.token_xy.device  # the model's
        return self.forward_packed(points.to(device), batch_index.to(device), batch_size)

    def forward_packed(self, points: Tensor, batch_index: Tensor, batch_size: int) -> DetectorOutput:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen_base):
            tokens = self.bev_tokens(points, batch_index, batch_size)
            out = self._forward_base(tokens)
        return self._refined(out, points, batch_index)

    def bev_tokens(self, points: Tensor, batch_index: Tensor, batch_size: int) -> Tensor:
        """The BEV stage: packed points -> (B, D, H/4, W/4) tokens, each cell's feature map."""
        return self.backbone(self.pillars(points, batch_index, batch_size))

    def decode(self, tokens: Tensor, points: Tensor, batch_index: Tensor) -> DetectorOutput:
        """Everything after the BEV stage, on given tokens (B, D, h, w): an agent's own, or
        a map fused from several agents' (:mod:`cocmt.mapfusion`); the point refinement
        reads ``points`` (packed, each cloud's in the tokens' frame)."""
        return self._refined(self._forward_base(tokens), points, batch_index)

    def _refined(self, out: DetectorOutput, points: Tensor, batch_index: Tensor) -> DetectorOutput:
        if self.refiner is None:
            return out
        queries, message_codes, message_logits, codes, logits = self.refiner(
            out.queries, out.layer_codes[-1], out.layer_logits[-1], points, batch_index)
        # Two more supervised layers: the message head on x', then the refined boxes (last).
        layer_codes = torch.cat([out.layer_codes, message_codes[None], codes[None]])  # (layers + 2, B, Q, 8)
        layer_logits = torch.cat([out.layer_logits, message_logits[None], logits[None]])  # (layers + 2, B, Q, C)
        return DetectorOutput(layer_codes=layer_codes, layer_logits=layer_logits, queries=queries,
                              centres=codes[..., :3], scores=foreground_scores(logits, self.classification),
                              heatmap=out.heatmap, dense_codes=out.dense_codes, tokens=out.tokens)

    def _forward_base(self, tokens: Tensor) -> DetectorOutput:
        """Centre head, decoder and its heads on (B, D, H/4, W/4) tokens."""
        b, d, _, _ = tokens.shape
        memory = tokens.flatten(2).transpose(1, 2)  # (B, T, D), row-major (y, x)
        memory_pos = self.position(self.token_xy).expand(b, -1, -1)  # (B, T, D)
        q = self.num_queries
        heat = dense = None
        if self.query_init == "heatmap":
            heat, dense = self.centre(memory)  # (B, h, w) logits, (B, h, w, 8) codes
            with torch.no_grad():
                # The Q hottest tokens, without TransFusion's 3x3 peak filter: on 3.2 m
                # tokens cars in adjacent lanes or one queue sit in neighbouring cells
                # (43 % of training vehicles), and measured at step 2,300 the filter left
                # 68 % of the vehicles' cells without a query (top-150 alone: 2 %).
                top = heat.flatten(1).topk(q, dim=1).indices  # (B, Q) token indices
                centres = torch.gather(dense.flatten(1, 2)[..., :3], 1, top[..., None].expand(-1, -1, 3))
                reference = normalise_centres(centres, **self.range_kwargs)  # (B, Q, 3) in [0, 1]
            content = torch.gather(memory, 1, top[..., None].expand(-1, -1, d))  # (B, Q, D)
            query_pos = self.position(reference[..., :2])  # (B, Q, D)
        else:
            query_pos = self.position(self.reference[:, :2]).expand(b, -1, -1)  # (B, Q, D)
            content = memory.new_zeros(b, q, d)  # query content starts at zero
            reference = self.reference.expand(b, -1, -1)  # references stay fixed across layers
        return decode_queries(self, content, query_pos, memory, memory_pos, reference,
                              heatmap=heat, dense_codes=dense, tokens=tokens)


def decode_queries(detector: nn.Module, content: Tensor, query_pos: Tensor, memory: Tensor,
                   memory_pos: Tensor, reference: Tensor, **extra) -> DetectorOutput:
    """A detector's decoder and per-layer heads on its queries (B, Q, D) over its tokens
    (B, T, D) -> DetectorOutput (``extra``: the detector's own fields); CMT-L and CMT-C
    share this half."""
    layers = detector.decoder(content, query_pos, memory, memory_pos)
    codes, logits = zip(*(head(x, reference) for head, x in zip(detector.heads, layers)))
    layer_codes, layer_logits = torch.stack(codes), torch.stack(logits)  # (layers, B, Q, 8 / C)
    return DetectorOutput(layer_codes=layer_codes, layer_logits=layer_logits, queries=layers[-1],
                          centres=layer_codes[-1, ..., :3],
                          scores=foreground_scores(layer_logits[-1], detector.classification), **extra)


def build_detector(cfg: ModelConfig, generator: torch.Generator | int | None = None) -> CMTDetector:
    return seeded_build(lambda: CMTDetector(
        range_xy_m=cfg.range_xy_m, z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m, pillar_m=cfg.pillar_m,
        pillar_channels=cfg.pillar_channels, backbone_layers=cfg.backbone_layers,
        backbone_channels=cfg.backbone_channels, upsample_channels=cfg.upsample_channels,
        width=cfg.width, num_queries=cfg.num_queries, decoder_layers=cfg.decoder_layers,
        heads=cfg.heads, ffn_dim=cfg.ffn_dim, dropout=cfg.dropout,
        attention_dropout=cfg.attention_dropout, head_hidden=cfg.head_hidden,
        num_logits=cfg.num_logits, classification=cfg.classification,
        query_init=cfg.query_init, refine_points=cfg.refine_points), generator)
