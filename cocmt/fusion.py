"""Stage 2, cooperative fusion: messages of 1..L agents -> fused boxes in the ego frame.

For every frame: T(agent -> ego) from the poses, centres moved into the ego frame
(the ego's own stay as predicted), CAV queries aligned by MLN (ego untouched; with
``mln_time`` MLN also reads each message's age, ``QueryMessage.age_s``), every
query with a validity flag, then the EQFormer and its co-heads over the sequence of
every agent's slots. Messages may hold any number of queries from 0 to N; padding is
ordinary data, so no case is special.

While the validity mask is on, padded slots can neither see nor be seen, so a frame's
sequence is its messages end to end, as long as they are (frames of a batch padded to
the longest): a frame with the ego's 120 queries and four CAVs at k = 16 is 184 slots,
not 5 x 120. With the validity mask off (the paper's no-mask ablation) padding takes
part in attention, so every agent's block is padded to N and the frame to L agents.

With ``cohead_residual`` the co-heads refine each query's own box and score instead of
predicting them afresh. The prior of a slot is what its sender reported: the box and
score it sent with the query (``QueryMessage.codes``; a message without boxes gets the
size and yaw that the sender's head, ``prior``, a copy of the detector's head on the
shared queries, reads from the query). The prior's logits are that head's, shifted so
that the best class has the sent score. Zero residuals return the senders' boxes,
which late fusion merges by NMS; the co-heads learn where the fused evidence moves them.

With ``box_embedding`` each slot's query also carries an embedding of its prior (the
box and score its sender reported, in the ego frame) and of its sender's distance to
it, added before the EQFormer, so attention can compare the views' refined boxes.

With ``quality_head`` a small head reads each slot's last-layer features with its fused
box, class score and sender's distance, and predicts the BEV IoU of that box with its
object; the slot's score is then sqrt(class score x quality). One-to-one matching teaches
the class scores which slot is an object's positive, not how well its box is placed.

With ``sent_score_weight`` w a slot's score is its fused score ** (1 - w) x the score
its sender sent ** w (:func:`blend_sent_scores`), the rescoring shrunk toward the
sender's own confidence; w = 0 is the co-heads' scores alone.

With ``view_merge`` the last co-head refines, instead of its slot's sent box, a learned
weighted mean of the sent boxes of the slots around it, its object's other views
(``cocmt.viewmerge``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from cocmt.boxes import relative_pose
from cocmt.config import ModelConfig
from cocmt.eqformer import EQFormer, EQFormerOutput
from cocmt.heads import DetectionHead, foreground_scores, inverse_sigmoid, normalise_centres
from cocmt.init import seeded_build
from cocmt.message import QueryMessage
from cocmt.mln import MotionLayerNorm
from cocmt.viewmerge import ViewMerge


@dataclass(frozen=True)
class FusedBatch:
    """B frames packed as S slots each: ``queries`` (B, S, D) as received, ``centres``
    (B, S, 3, ego frame), ``scores`` (B, S), ``valid`` (B, S), ``agent`` (B, S) the message
    each slot came from (0 = the ego; padding's is arbitrary), ``transforms`` (B, L, 4, 4)
    agent -> ego, ``ages`` (B, L) each message's age in seconds; with residual co-heads the priors ``prior_codes`` (B, S, 8, ego frame)
    and ``prior_logits`` (B, S, C), detached; ``sender_range`` (B, S) metres from each slot's
    box to its sender's sensor."""

    queries: Tensor
    centres: Tensor
    scores: Tensor
    valid: Tensor
    agent: Tensor
    transforms: Tensor
    ages: Tensor
    prior_codes: Tensor | None = None
    prior_logits: Tensor | None = None
    sender_range: Tensor | None = None


@dataclass(frozen=True)
class FusionOutput:
    """EQFormer predictions over the S slots of each frame (see :class:`FusedBatch`).

    ``layer_codes`` (layers, B, S, 8) and ``layer_logits`` (layers, B, S, C) feed the
    losses; ``valid`` (B, S) marks real slots; ``scores`` (B, S) are the last layer's
    foreground probabilities (0 on padding and on slots sent from outside the range);
    ``blocked`` (B, S, S) is the mask used. With a quality head, ``quality_logits`` (B, S)
    predict each slot's last-layer box's BEV IoU with its object, ``quality`` is their
    sigmoid, and ``scores`` are sqrt(foreground probability x quality); with a sent-score
    weight they are blended with the senders' (:func:`blend_sent_scores`). With view merging,
    ``merged_codes`` (B, S, 8) are the merged boxes the last co-head refined.
    """

    layer_codes: Tensor
    layer_logits: Tensor
    valid: Tensor
    scores: Tensor
    blocked: Tensor
    quality_logits: Tensor | None = None
    merged_codes: Tensor | None = None

    @property
    def quality(self) -> Tensor | None:
        return None if self.quality_logits is None else torch.sigmoid(self.quality_logits)


# What the box embedding reads per slot: centre (3), log size (3), yaw (2), score, sender range.
BOX_FEATURES = 10
SIZE_CLAMP = 10.0   # log metres, in the box features
FAR_CLAMP = 4.0     # ranges, the sender's distance in the box features


class CooperativeFusion(nn.Module):
    def __init__(self, *, width: int, max_agents: int, slots: int, range_xy_m: float, z_min_m: float,
                 z_max_m: float, mln_frequencies: int, eqformer: EQFormer, classification: str,
                 trim_padding: bool = True, prior: DetectionHead | None = None,
                 mln_time: bool = False, box_embedding: bool = False, quality_head: bool = False,
                 quality_hidden: int = 64, view_merge_radius_m: float | None = None,
                 view_merge_min_score: float = 0.0, sent_score_weight: float = 0.0):
        super().__init__()
        self.width, self.max_agents, self.slots = width, max_agents, slots
        self.sent_score_weight = sent_score_weight
        self.trim_padding = trim_padding
        self.range_kwargs = dict(range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m)
        self.mln = MotionLayerNorm(width, mln_frequencies, time=mln_time)
        self.eqformer = eqformer
        self.classification = classification
        self.prior = prior  # registered last: a model without one draws the same weights
        self.box_embed = None  # after the prior, for the same reason
        if box_embedding:
            self.box_embed = nn.Sequential(nn.Linear(BOX_FEATURES, width), nn.ReLU(inplace=True),
                                           nn.Linear(width, width))
        self.quality = None  # last of all, for the same reason
        if quality_head:
            self.quality = nn.Sequential(nn.Linear(width + BOX_FEATURES, quality_hidden),
                                         nn.ReLU(inplace=True), nn.Linear(quality_hidden, 1))
        self.merge = None  # after the quality head, for the same reason
        if view_merge_radius_m is not None:
            self.merge = ViewMerge(width=width, hidden=quality_hidden, radius_m=view_merge_radius_m,
                                   range_xy_m=range_xy_m, min_score=view_merge_min_score)

    @torch.no_grad()
    def _prior(self, m: QueryMessage, transform: Tensor, centres: Tensor, codes: Tensor,
               logits: Tensor) -> tuple[Tensor, Tensor]:
        """Message ``m``'s boxes and logits as its sender reported them -> (k, 8) codes in the
        ego frame (``centres`` already moved there) and (k, C) logits whose best class is
        the sent score. ``codes`` and ``logits`` are the prior head's on ``m.queries``."""
        codes = codes if m.codes is None else m.codes.detach()
        sin, cos = codes[:, 6], codes[:, 7]
        h_sin, h_cos = transform[1, 0], transform[0, 0]  # the heading T adds (rotation about z)
        rotated = torch.stack([sin * h_cos + cos * h_sin, cos * h_cos - sin * h_sin], dim=-1)
        logits = logits + (inverse_sigmoid(m.scores.detach()) - logits.amax(-1))[:, None]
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
        device = self.mln.gamma.weight.device  # the model's: messages are moved there
        frames = [[m.to(device) for m in frame] for frame in frames]
        full = not self.trim_padding
        l = self.max_agents if full else max(len(frame) for frame in frames)
        residual = self.prior is not None
        packed, transforms, ages = [], [], []
        for frame in frames:
            ego_pose = frame[0].pose_matrix()
            if residual:  # the prior head once over the frame's queries
                codes, logits = self.prior(torch.cat([m.queries for m in frame])[None],
                                           torch.full((1, sum(m.k for m in frame), 3), 0.5, device=device))
                codes, logits = codes[0].split([m.k for m in frame]), logits[0].split([m.k for m in frame])
            blocks = []  # per agent: queries, centres, scores, valid, agent[, prior codes, logits]
            for slot, m in enumerate(frame):
                t = torch.as_tensor(np.eye(4) if slot == 0 else relative_pose(m.pose_matrix(), ego_pose),
                                    dtype=torch.float32, device=device)
                c = m.centres @ t[:3, :3].T + t[:3, 3]  # (k, 3) ego frame; the ego's own unchanged
                blocks.append([m.queries, c, m.scores, torch.ones(m.k, dtype=torch.bool, device=device),
                               torch.full((m.k,), slot, dtype=torch.long, device=device)])
                if residual:
                    blocks[-1] += self._prior(m, t, c.detach(), codes[slot], logits[slot])
                blocks[-1].append(m.centres[:, :2].detach().norm(dim=-1))
                transforms.append(t)
                ages.append(0.0 if slot == 0 else float(m.age_s))
            for _ in range(len(frame), l):  # agents the frame lacks: padding in the full layout
                blocks.append([b[:0] for b in blocks[0]])
                transforms.append(torch.eye(4, device=device))
                ages.append(0.0)
            width = self.slots if full else 0  # the full layout pads each agent to N slots
            packed.append([torch.cat([_padded(agent[i], width) for agent in blocks])
                           for i in range(len(blocks[0]))])
        s = max(1, max(len(columns[0]) for columns in packed))  # frames padded to the longest
        stacked = [torch.stack([_padded(columns[i], s) for columns in packed]) for i in range(len(packed[0]))]
        return FusedBatch(*stacked[:5], transforms=torch.stack(transforms).view(len(frames), l, 4, 4),
                          ages=torch.tensor(ages, dtype=torch.float32, device=device).view(len(frames), l),
                          prior_codes=stacked[5] if residual else None,
                          prior_logits=stacked[6] if residual else None, sender_range=stacked[-1])

    def forward(self, frames: Sequence[Sequence[QueryMessage]]) -> FusionOutput:
        """B frames, each a list of 1..L messages with the ego's own first."""
        return self.forward_packed(self.pack(frames))

    def forward_packed(self, batch: FusedBatch) -> FusionOutput:
        aligned = self.mln(batch.queries, batch.transforms, batch.agent, batch.ages)  # (B, S, D)
        x = torch.where((batch.agent == 0)[..., None], batch.queries, aligned)  # the ego untouched
        valid, centres, sent, prior_codes, prior_logits = _finite_slots(batch, x)
        x = torch.where(valid[..., None], x, 0.0)  # padding stays zero after MLN's shift
        reference = normalise_centres(centres, **self.range_kwargs)  # (B, S, 3) in [0, 1]
        sender_range = torch.where(valid, batch.sender_range, 0.0)
        prior = {}
        if prior_codes is not None:
            prior = dict(prior_codes=prior_codes, prior_logits=prior_logits)
        if self.box_embed is not None and prior_codes is not None:
            x = x + torch.where(valid[..., None], self.box_embed(self._box_features(
                prior_codes, reference, sent, sender_range)), 0.0)
        last_prior, merged = None, []
        if self.merge is not None and prior_codes is not None:
            def last_prior(features: Tensor) -> tuple[Tensor, Tensor]:
                merged.append(self.merge(features, prior_codes, sent, sender_range, valid)[0])
                return normalise_centres(merged[-1][..., :3], **self.range_kwargs), merged[-1]
        out: EQFormerOutput = self.eqformer(x, reference, valid, centres, sent, **prior,
                                            last_prior=last_prior)
        # A slot whose sent centre lies outside the ego's range has its reference clamped
        # to the range's edge, where its box would land: it takes part in attention but
        # scores 0. Measured on validation (100 frames, k = 50, the weights before residual
        # co-heads), keeping those edge boxes held CoCMT AP@0.3 at 0.897 against 0.923.
        inside = (centres[..., :2].abs() <= self.range_kwargs["range_xy_m"]).all(-1)
        scores = foreground_scores(out.layer_logits[-1], self.classification) * valid * inside
        quality = None
        if self.quality is not None:  # its loss reaches the EQFormer's features, never a box
            codes = out.layer_codes[-1].detach()
            boxes = self._box_features(codes, normalise_centres(codes[..., :3], **self.range_kwargs),
                                       scores.detach(), sender_range)
            quality = self.quality(torch.cat([out.layer_features[-1], boxes], dim=-1))[..., 0]
            scores = (scores * torch.sigmoid(quality)).sqrt()
        scores = blend_sent_scores(scores, sent, self.sent_score_weight)
        return FusionOutput(layer_codes=out.layer_codes, layer_logits=out.layer_logits, valid=valid,
                            scores=scores, blocked=out.blocked, quality_logits=quality,
                            merged_codes=merged[-1] if merged else None)

    def _box_features(self, codes: Tensor, reference: Tensor, scores: Tensor,
                      sender_range: Tensor) -> Tensor:
        """(B, S, BOX_FEATURES): each slot's box ``codes`` (centre in [0, 1] of the range,
        log size, yaw's sine and cosine), its score, and its sender's distance over the range.
        Log sizes are clamped to +-10 and the distance to 4 ranges: an absurd but finite sender
        (a centre of 1e30, whose distance overflows to inf) must not turn a feature into inf,
        and inf times weights of both signs into NaN. A real slot is far inside both bounds."""
        far = (sender_range / self.range_kwargs["range_xy_m"]).clamp(0.0, FAR_CLAMP)[..., None]
        sizes = codes[..., 3:6].clamp(-SIZE_CLAMP, SIZE_CLAMP)
        return torch.cat([reference, sizes, codes[..., 6:], scores[..., None], far], dim=-1)


def blend_sent_scores(fused: Tensor, sent: Tensor, weight: float) -> Tensor:
    """Fused scores shrunk toward the scores their senders sent: fused ** (1 - weight) x
    sent ** weight, elementwise (any shapes that broadcast), and 0 wherever ``fused`` is
    0 (padding, slots outside the range). ``weight`` 0 returns ``fused`` itself."""
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight must lie in [0, 1], got {weight}")
    if weight == 0.0:
        return fused
    tiny = torch.finfo(fused.dtype).tiny   # logs of 0 would turn the gradient to nan
    blended = torch.exp((1.0 - weight) * fused.clamp_min(tiny).log() + weight * sent.clamp(tiny, 1.0).log())
    return torch.where(fused > 0, blended, torch.zeros_like(blended))


def _padded(t: Tensor, length: int) -> Tensor:
    """``t`` (n, ...) with zero (False) rows appended up to ``length``."""
    if len(t) >= length:
        return t
    return torch.cat([t, t.new_zeros((length - len(t),) + t.shape[1:])])


def _finite_slots(batch: FusedBatch, x: Tensor
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
    """``batch`` with every slot whose numbers are not all finite made padding.

    A sender's absurd but finite values (a feature of 1e30) overflow float32 in MLN's
    layer norm (the variance), its pose in MLN's encoding or its box in the move to the
    ego frame; one NaN slot would then turn every slot NaN through attention, where a
    blocked key still multiplies its value by a zero weight. Such a slot is dropped
    here, before attention, so only that sender's own slots are lost. ``x`` is the
    (B, S, D) aligned queries; returns valid (B, S), centres, scores and the priors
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
                    use_validity=cfg.use_validity_mask, isolated=not cfg.eqformer_attention)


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
        trim_padding=cfg.use_validity_mask, prior=prior(), mln_time=cfg.mln_time,
        box_embedding=cfg.box_embedding, quality_head=cfg.quality_head, quality_hidden=cfg.head_hidden,
        view_merge_radius_m=cfg.view_merge_radius_m if cfg.view_merge else None,
        view_merge_min_score=cfg.view_merge_min_score, sent_score_weight=cfg.sent_score_weight),
        generator)
    if fusion.box_embed is not None:
        with torch.no_grad():  # at the start the embedding adds nothing
            fusion.box_embed[-1].weight.zero_()
            fusion.box_embed[-1].bias.zero_()
    if cfg.cohead_residual:
        for head in fusion.eqformer.heads:
            head.zero_residuals()  # at the start the co-heads return the senders' boxes
    return fusion
