"""Stage 2, cooperative fusion: messages of 1..L agents -> fused boxes in the ego frame.

For every frame: T(agent -> ego) from the poses, centres moved into the ego frame
(the ego's own stay as predicted), CAV queries aligned by MLN (ego untouched), each
agent's queries zero-padded to N slots with a validity flag and the agents padded to L,
then the EQFormer and its co-heads over the L * N sequence. Messages may hold any number
of queries from 0 to N; padding is ordinary data, so no case is special.

While the validity mask is on, padded slots can neither see nor be seen, so the padding
is trimmed to what the batch needs (the most agents and the largest message in it): the
real slots' outputs are the same, and a frame with two CAVs at k = 10 costs a fraction
of the full 5 x 64. With the validity mask off (the paper's no-mask ablation) padding
takes part in attention, so the sequence is always padded to the full L x N.

With ``cohead_residual`` the co-heads refine each query's own box and score instead of
predicting them afresh. The prior of a slot is what its sender reported: the box and
score it sent with the query (``QueryMessage.codes``; a message without boxes gets the
size and yaw that the sender's head, ``prior``, a copy of the detector's head on the
shared queries, reads from the query). The prior's logits are that head's, shifted so
that the best class has the sent score. Zero residuals return the senders' boxes,
which late fusion merges by NMS; the co-heads learn where the fused evidence moves them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cocmt.boxes import relative_pose
from cocmt.config import ModelConfig
from cocmt.eqformer import EQFormer, EQFormerOutput
from cocmt.heads import DetectionHead, foreground_scores, inverse_sigmoid, normalise_centres
from cocmt.init import seeded_build
from cocmt.message import QueryMessage
from cocmt.mln import MotionLayerNorm


@dataclass(frozen=True)
class FusedBatch:
    """B frames packed (L agents, N slots each): ``queries`` (B, L, N, D) as received, ``centres`` (B, L, N, 3, ego frame),
    ``scores`` (B, L, N), ``valid`` (B, L, N), ``transforms`` (B, L, 4, 4) agent -> ego; with
    residual co-heads the priors ``prior_codes`` (B, L, N, 8, ego frame) and ``prior_logits``
    (B, L, N, C), detached."""

    queries: Tensor
    centres: Tensor
    scores: Tensor
    valid: Tensor
    transforms: Tensor
    prior_codes: Tensor | None = None
    prior_logits: Tensor | None = None


@dataclass(frozen=True)
class FusionOutput:
    """EQFormer predictions over S = L * N slots per frame (L, N trimmed to the batch's need).

    ``layer_codes`` (layers, B, S, 8) and ``layer_logits`` (layers, B, S, C) feed the
    losses; ``valid`` (B, S) marks real slots; ``scores`` (B, S) are the last layer's
    foreground probabilities (0 on padding and on slots sent from outside the range);
    ``blocked`` (B, S, S) is the mask used.
    """

    layer_codes: Tensor
    layer_logits: Tensor
    valid: Tensor
    scores: Tensor
    blocked: Tensor


class CooperativeFusion(nn.Module):
    def __init__(self, *, width: int, max_agents: int, slots: int, range_xy_m: float, z_min_m: float,
                 z_max_m: float, mln_frequencies: int, eqformer: EQFormer, classification: str,
                 trim_padding: bool = True, prior: DetectionHead | None = None):
        super().__init__()
        self.width, self.max_agents, self.slots = width, max_agents, slots
        self.trim_padding = trim_padding
        self.range_kwargs = dict(range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m)
        self.mln = MotionLayerNorm(width, mln_frequencies)
        self.eqformer = eqformer
        self.classification = classification
        self.prior = prior  # registered last: a model without one draws the same weights

    @torch.no_grad()
    def _prior(self, m: QueryMessage, transform: Tensor, centres: Tensor) -> tuple[Tensor, Tensor]:
        """Message ``m``'s boxes and logits as its sender reported them -> (k, 8) codes in the
        ego frame (``centres`` already moved there) and (k, C) logits whose best class is
        the sent score."""
        codes, logits = self.prior(m.queries[None], torch.full_like(centres, 0.5)[None])
        codes = codes[0] if m.codes is None else m.codes.detach()
        sin, cos = codes[:, 6], codes[:, 7]
        h_sin, h_cos = transform[1, 0], transform[0, 0]  # the heading T adds (rotation about z)
        rotated = torch.stack([sin * h_cos + cos * h_sin, cos * h_cos - sin * h_sin], dim=-1)
        logits = logits[0] + (inverse_sigmoid(m.scores.detach()) - logits[0].amax(-1))[:, None]
        return torch.cat([centres, codes[:, 3:6], rotated], dim=-1), logits

    def pack(self, frames: Sequence[Sequence[QueryMessage]]) -> FusedBatch:
        """Frames of messages (ego's own first) -> padded tensors in the ego frame."""
        if not frames:
            raise ValueError("fusion needs at least one frame")
        for frame in frames:
            if not 1 <= len(frame) <= self.max_agents:
                raise ValueError(f"a frame needs 1..{self.max_agents} messages (ego first), got {len(frame)}")
            for m in frame:
                if m.k > self.slots:
                    raise ValueError(f"message of agent {m.agent_id!r} holds {m.k} queries > {self.slots} slots")
        l, n = self.max_agents, self.slots
        if self.trim_padding:
            l = max(len(frame) for frame in frames)
            n = max(1, max(m.k for frame in frames for m in frame))
        queries, centres, scores, valid, transforms = [], [], [], [], []
        priors, prior_logits = [], []  # with residual co-heads
        residual, num_logits = self.prior is not None, self.eqformer.heads[0].cls[-1].out_features
        for frame in frames:
            ego_pose = frame[0].pose_matrix()
            for slot in range(l):
                if slot < len(frame):
                    m = frame[slot]
                    t = torch.as_tensor(np.eye(4) if slot == 0 else relative_pose(m.pose_matrix(), ego_pose),
                                        dtype=torch.float32, device=m.queries.device)
                    c = m.centres @ t[:3, :3].T + t[:3, 3]  # (k, 3) ego frame; the ego's own unchanged
                    pad = n - m.k
                    queries.append(F.pad(m.queries, (0, 0, 0, pad)))
                    centres.append(F.pad(c, (0, 0, 0, pad)))
                    scores.append(F.pad(m.scores, (0, pad)))
                    valid.append(torch.arange(n, device=m.queries.device) < m.k)
                    if residual:
                        codes, prior = self._prior(m, t, c.detach())
                        priors.append(F.pad(codes, (0, 0, 0, pad)))
                        prior_logits.append(F.pad(prior, (0, 0, 0, pad)))
                else:
                    device = frame[0].queries.device
                    t = torch.eye(4, device=device)
                    queries.append(torch.zeros(n, self.width, device=device))
                    centres.append(torch.zeros(n, 3, device=device))
                    scores.append(torch.zeros(n, device=device))
                    valid.append(torch.zeros(n, dtype=torch.bool, device=device))
                    if residual:
                        priors.append(torch.zeros(n, 8, device=device))
                        prior_logits.append(torch.zeros(n, num_logits, device=device))
                transforms.append(t)
        b = len(frames)
        return FusedBatch(queries=torch.stack(queries).view(b, l, n, self.width),  # (B, L, N, D)
                          centres=torch.stack(centres).view(b, l, n, 3),
                          scores=torch.stack(scores).view(b, l, n),
                          valid=torch.stack(valid).view(b, l, n),
                          transforms=torch.stack(transforms).view(b, l, 4, 4),
                          prior_codes=torch.stack(priors).view(b, l, n, 8) if residual else None,
                          prior_logits=(torch.stack(prior_logits).view(b, l, n, num_logits)
                                        if residual else None))

    def forward(self, frames: Sequence[Sequence[QueryMessage]]) -> FusionOutput:
        """B frames, each a list of 1..L messages with the ego's own first."""
        return self.forward_packed(self.pack(frames))

    def forward_packed(self, batch: FusedBatch) -> FusionOutput:
        b, l, n, d = batch.queries.shape
        aligned = self.mln(batch.queries[:, 1:], batch.transforms[:, 1:])  # (B, L-1, N, D)
        x = torch.cat([batch.queries[:, :1], aligned], dim=1)  # (B, L, N, D), ego untouched
        valid, centres, scores, prior_codes, prior_logits = _finite_slots(batch, x)
        x = torch.where(valid[..., None], x, 0.0)  # padding stays zero after MLN's shift
        reference = normalise_centres(centres, **self.range_kwargs)  # (B, L, N, 3) in [0, 1]
        prior = {}
        if prior_codes is not None:
            prior = dict(prior_codes=prior_codes.reshape(b, l * n, -1),
                         prior_logits=prior_logits.reshape(b, l * n, -1))
        out: EQFormerOutput = self.eqformer(
            x.reshape(b, l * n, d), reference.reshape(b, l * n, 3), valid.reshape(b, l * n),
            centres.reshape(b, l * n, 3), scores.reshape(b, l * n), **prior)  # S = L * N
        # A slot whose sent centre lies outside the ego's range has its reference clamped
        # to the range's edge, where its box would land: it takes part in attention but
        # scores 0. Measured on validation (100 frames, k = 50, the weights before residual
        # co-heads), keeping those edge boxes held CoCMT AP@0.3 at 0.897 against 0.923.
        inside = (centres[..., :2].abs() <= self.range_kwargs["range_xy_m"]).all(-1)
        valid = valid.reshape(b, l * n)
        scores = foreground_scores(out.layer_logits[-1], self.classification) * valid
        scores = scores * inside.reshape(b, l * n)
        return FusionOutput(layer_codes=out.layer_codes, layer_logits=out.layer_logits, valid=valid,
                            scores=scores, blocked=out.blocked)


def _finite_slots(batch: FusedBatch, x: Tensor
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
    """``batch`` with every slot whose numbers are not all finite made padding.

    A sender's absurd but finite values (a feature of 1e30) overflow float32 in MLN's
    layer norm (the variance), its pose in MLN's encoding or its box in the move to the
    ego frame; one NaN slot would then turn every slot NaN through attention, where a
    blocked key still multiplies its value by a zero weight. Such a slot is dropped
    here, before attention, so only that sender's own slots are lost. ``x`` is the
    (B, L, N, D) aligned queries; returns valid (B, L, N), centres, scores and the priors
    with the dropped slots zeroed.
    """
    finite = (torch.isfinite(x).all(-1) & torch.isfinite(batch.centres).all(-1)
              & torch.isfinite(batch.scores))  # (B, L, N)
    if batch.prior_codes is not None:
        finite &= torch.isfinite(batch.prior_codes).all(-1) & torch.isfinite(batch.prior_logits).all(-1)
    valid = batch.valid & finite

    def zeroed(t: Tensor | None) -> Tensor | None:
        if t is None:
            return None
        return torch.where(valid.reshape(valid.shape + (1,) * (t.dim() - valid.dim())), t, 0.0)

    return valid, zeroed(batch.centres), zeroed(batch.scores), zeroed(batch.prior_codes), \
        zeroed(batch.prior_logits)


def build_eqformer(cfg: ModelConfig) -> EQFormer:
    return EQFormer(width=cfg.width, heads=cfg.heads, ffn_dim=cfg.ffn_dim, dropout=cfg.dropout,
                    attention_dropout=cfg.attention_dropout,
                    layers=cfg.eqformer_layers, head_hidden=cfg.head_hidden, num_logits=cfg.num_logits,
                    range_xy_m=cfg.range_xy_m, z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m,
                    softmax=cfg.classification == "softmax",
                    tau_m=cfg.proximity_m if cfg.use_proximity_mask else None,
                    theta=cfg.score_threshold if cfg.use_score_mask else None,
                    use_validity=cfg.use_validity_mask)


def build_fusion(cfg: ModelConfig, generator: torch.Generator | int | None = None) -> CooperativeFusion:
    def prior() -> DetectionHead | None:
        if not cfg.cohead_residual:
            return None
        return DetectionHead(width=cfg.width, hidden=cfg.head_hidden, num_logits=cfg.num_logits,
                             range_xy_m=cfg.range_xy_m, z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m,
                             softmax=cfg.classification == "softmax")

    fusion = seeded_build(lambda: CooperativeFusion(
        width=cfg.width, max_agents=cfg.max_agents, slots=cfg.fusion_queries, range_xy_m=cfg.range_xy_m,
        z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m, mln_frequencies=cfg.mln_frequencies,
        eqformer=build_eqformer(cfg), classification=cfg.classification,
        trim_padding=cfg.use_validity_mask, prior=prior()), generator)
    if cfg.cohead_residual:
        for head in fusion.eqformer.heads:
            head.zero_residuals()  # at the start the co-heads return the senders' boxes
    return fusion
