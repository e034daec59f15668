"""Set losses with deep supervision over every decoder and EQFormer layer.

Each layer is matched on its own (Hungarian) and pays a classification loss over all
its (valid) queries plus a code-weighted L1 on its matched boxes. Classification is
either the CoCMT code's softmax cross-entropy (class weights 1.0 vehicle / 0.1
background, normalised by the summed weights, the default) or CMT's sigmoid focal loss
(gamma 2, alpha 0.25, normalised by the number of matched targets). With ``iou_targets``
a matched query's focal target is the BEV IoU of its box with its object (detached)
instead of 1, the quality focal loss of GFL: scores then rank boxes by how well they are
placed, which is what AP at a high IoU threshold counts. With ``quality_assign`` every
valid query's focal target is its box's best BEV IoU with any object (one-to-many), so
duplicates are not taught to vanish: post-processing's NMS removes them, keeping the box
scored as best placed. With ``bag_assign`` an object's queries are a bag (every valid
query whose box has BEV IoU > 0.5 with it, and its Hungarian match) whose probability is
the noisy-or of their scores, the score merging NMS gives the object
(``cocmt.boxes.merge_bev``); the loss is the focal loss of that probability, and every
query in no bag is a focal negative, so views of one object share its score without
being taught to vanish. The box L1 stays on the Hungarian matches.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cocmt.boxes import bev_iou
from cocmt.dense import centre_cells
from cocmt.heads import boxes_to_codes, codes_to_boxes
from cocmt.matcher import CODE_WEIGHTS, HungarianMatcher


@dataclass(frozen=True)
class LossTerms:
    """``total`` (scalar, differentiable) and per-layer parts as floats for logging."""

    total: Tensor
    cls: list[float]
    reg: list[float]


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, gamma: float = 2.0, alpha: float = 0.25,
                       soft: bool = False) -> Tensor:
    """Element-wise focal loss; ``targets`` one-hot like ``logits``. ``soft``: targets in
    [0, 1] (quality focal loss), the modulating factor |t - p|^gamma and alpha on t > 0."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    if soft:
        alpha_t = torch.where(targets > 0, alpha, 1 - alpha)
        return alpha_t * (targets - p).abs() ** gamma * ce
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


class SetLoss(nn.Module):
    """Loss of one stage over all its layers: (layers, B, Q, 8) codes + (layers, B, Q, C) logits."""

    def __init__(self, *, num_classes: int = 1, classification: str = "softmax", cls_weight: float = 2.0,
                 reg_weight: float = 0.25, background_weight: float = 0.1,
                 code_weights: Sequence[float] = CODE_WEIGHTS, match_cls_weight: float = 2.0,
                 match_reg_weight: float = 0.25, iou_targets: bool = False, quality_assign: bool = False,
                 bag_assign: bool = False):
        super().__init__()
        if classification not in ("softmax", "focal"):
            raise ValueError(f"classification must be 'softmax' or 'focal', got {classification!r}")
        for name, on in (("iou_targets", iou_targets), ("quality_assign", quality_assign),
                         ("bag_assign", bag_assign)):
            if on and classification != "focal":
                raise ValueError(f"{name} needs focal classification")
        self.iou_targets, self.quality_assign, self.bag_assign = iou_targets, quality_assign, bag_assign
        self.num_classes, self.classification = num_classes, classification
        self.cls_weight, self.reg_weight = cls_weight, reg_weight
        self.matcher = HungarianMatcher(cls_weight=match_cls_weight, reg_weight=match_reg_weight,
                                        code_weights=code_weights, classification=classification)
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32), persistent=False)
        class_weights = [1.0] * num_classes + [background_weight]
        self.register_buffer("class_weights", torch.tensor(class_weights), persistent=False)

    def forward(self, layer_codes: Tensor, layer_logits: Tensor, target_boxes: Sequence[Tensor],
                target_labels: Sequence[Tensor] | None = None, valid: Tensor | None = None) -> LossTerms:
        """target_boxes: per frame (M_b, 7) x, y, z, l, w, h, yaw in the predicting frame;
        target_labels: per frame (M_b,) class indices (default all 0, "vehicle")."""
        n_layers, b, q, _ = layer_codes.shape
        assert layer_logits.shape[:3] == (n_layers, b, q) and len(target_boxes) == b
        if target_labels is None:
            target_labels = [torch.zeros(len(t), dtype=torch.long, device=t.device) for t in target_boxes]
        target_codes = [boxes_to_codes(t.to(layer_codes.dtype)) for t in target_boxes]
        device = layer_codes.device
        valid = torch.ones(b, q, dtype=torch.bool, device=device) if valid is None else valid
        num_pos = max(sum(len(t) for t in target_boxes), 1)
        total = layer_codes.new_zeros(())
        cls_parts, reg_parts = [], []
        for codes, logits in zip(layer_codes, layer_logits):
            matches = self.matcher(codes, logits, target_codes, target_labels, valid)
            labels = torch.full((b, q), self.num_classes, dtype=torch.long, device=device)  # background
            quality = torch.ones(b, q, dtype=logits.dtype, device=device) if self.iou_targets else None
            pred_rows, pred_cols, tgt = [], [], []
            for i, (rows, cols) in enumerate(matches):
                labels[i, rows] = target_labels[i][cols]
                pred_rows.append(torch.full_like(rows, i))
                pred_cols.append(rows)
                tgt.append(target_codes[i][cols])
                if quality is not None and len(rows):
                    quality[i, rows] = matched_iou(codes[i, rows], target_boxes[i][cols]).to(quality)
            if self.bag_assign:
                bags = bag_members(codes, target_boxes, matches, valid)
                cls = noisy_or_bag_loss(logits, bags, target_labels, valid) / num_pos
            elif self.quality_assign:
                soft = best_iou_targets(codes, target_boxes, target_labels, self.num_classes)
                cls = sigmoid_focal_loss(logits[valid], soft[valid].to(logits), soft=True).sum() / num_pos
            else:
                cls = self._classification(logits[valid], labels[valid], num_pos,
                                           None if quality is None else quality[valid])
            bi, qi = torch.cat(pred_rows), torch.cat(pred_cols)
            reg = ((codes[bi, qi] - torch.cat(tgt)).abs() * self.code_weights).sum() / num_pos
            total = total + self.cls_weight * cls + self.reg_weight * reg
            cls_parts.append(float(cls.detach()))
            reg_parts.append(float(reg.detach()))
        return LossTerms(total=total, cls=cls_parts, reg=reg_parts)

    def _classification(self, logits: Tensor, labels: Tensor, num_pos: int,
                        quality: Tensor | None = None) -> Tensor:
        if len(labels) == 0:
            return logits.sum() * 0.0
        if self.classification == "softmax":
            return F.cross_entropy(logits, labels, weight=self.class_weights)  # mean over summed weights
        onehot = F.one_hot(labels, self.num_classes + 1)[:, : self.num_classes].to(logits.dtype)
        if quality is not None:
            return sigmoid_focal_loss(logits, onehot * quality[:, None], soft=True).sum() / num_pos
        return sigmoid_focal_loss(logits, onehot).sum() / num_pos


@torch.no_grad()
def matched_iou(codes: Tensor, boxes: Tensor) -> Tensor:
    """BEV IoU of each predicted box code (M, 8) with its matched target box (M, 7) -> (M,)."""
    pred = codes_to_boxes(codes.detach().double()).cpu().numpy()
    iou = bev_iou(pred, boxes.detach().double().cpu().numpy())
    return torch.from_numpy(np.diagonal(iou).copy()).to(codes.device)


def _best_overlap(codes: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor]:
    """(Q, 8) predicted codes and (M >= 1, 7) objects -> each query's best BEV IoU and its object."""
    pred = codes_to_boxes(codes.detach().double()).cpu().numpy()
    return torch.from_numpy(bev_iou(pred, boxes.detach().double().cpu().numpy())).max(dim=1)


@torch.no_grad()
def best_iou_targets(codes: Tensor, target_boxes: Sequence[Tensor], target_labels: Sequence[Tensor],
                     num_classes: int) -> Tensor:
    """(B, Q, 8) predicted codes -> (B, Q, num_classes) soft targets: each query's best BEV IoU
    with any object, in that object's class column (0 for a query touching none)."""
    b, q, _ = codes.shape
    out = torch.zeros(b, q, num_classes, dtype=torch.float64)
    for i, (boxes, labels) in enumerate(zip(target_boxes, target_labels)):
        if len(boxes) == 0:
            continue
        best, which = _best_overlap(codes[i], boxes)
        out[i, torch.arange(q), labels.cpu()[which]] = best
    return out.to(codes.device)


@torch.no_grad()
def bag_members(codes: Tensor, target_boxes: Sequence[Tensor], matches: Sequence[tuple[Tensor, Tensor]],
                valid: Tensor, bag_iou: float = 0.5) -> Tensor:
    """(B, Q) index of the object whose bag each query is in, -1 for none: its best-overlapping
    object when their BEV IoU exceeds ``bag_iou``; a Hungarian match is always in its object's."""
    b, q, _ = codes.shape
    out = torch.full((b, q), -1, dtype=torch.long)
    for i, boxes in enumerate(target_boxes):
        if len(boxes):
            best, which = _best_overlap(codes[i], boxes)
            out[i] = torch.where(best > bag_iou, which, out[i])
        rows, cols = matches[i]
        out[i, rows.cpu()] = cols.cpu()
    out[~valid.cpu()] = -1
    return out.to(codes.device)


def noisy_or_bag_loss(logits: Tensor, bags: Tensor, target_labels: Sequence[Tensor], valid: Tensor,
                      gamma: float = 2.0, alpha: float = 0.25) -> Tensor:
    """Summed focal loss of each object's noisy-or bag probability, plus focal negatives for
    every other (query, class) of the valid queries. logits (B, Q, C), bags from ``bag_members``."""
    total = logits.new_zeros(())
    for i, labels in enumerate(target_labels):
        member = bags[i] >= 0
        positive = torch.zeros_like(logits[i], dtype=torch.bool)  # (Q, C)
        if member.any():
            obj = bags[i][member]
            cls = labels.to(obj.device)[obj]
            positive[member.nonzero()[:, 0], cls] = True
            # -log(1 - p) = softplus(l); the bag's 1 - P is exp(-sum of them)
            miss = torch.zeros(len(labels), dtype=logits.dtype, device=logits.device).index_add(
                0, obj, F.softplus(logits[i][member, cls]))
            miss = miss[torch.unique(obj)].clamp_min(1e-6)
            p_miss = torch.exp(-miss)
            total = total + (alpha * p_miss ** gamma * -torch.log(-torch.expm1(-miss))).sum()
        negative = valid[i][:, None] & ~positive
        total = total + sigmoid_focal_loss(logits[i][negative], torch.zeros_like(logits[i][negative])).sum()
    return total


# Slots a quality head learns on: those whose box overlaps an object at least this much,
# the boxes a merging NMS gathers around an object and chooses among (IoU-Net trains on
# boxes above 0.5 with their object; the merge IoU here is 0.5 against the leading box).
QUALITY_MIN_IOU = 0.3


def _near_slots(codes: Tensor, target_boxes: Sequence[Tensor], valid: Tensor, min_iou: float):
    """Per frame i with objects and valid slots: (i, the valid slots' rows whose boxes
    (``codes`` (B, S, 8), detached) overlap an object at BEV IoU >= ``min_iou``, their best
    IoU, the object it is with)."""
    for i, boxes in enumerate(target_boxes):
        rows = valid[i].nonzero()[:, 0]
        if len(boxes) == 0 or len(rows) == 0:
            continue
        best, which = _best_overlap(codes[i][rows], boxes)
        near = best >= min_iou
        yield i, rows[near.to(rows.device)], best[near], which[near]


def quality_loss(quality_logits: Tensor, codes: Tensor, target_boxes: Sequence[Tensor],
                 valid: Tensor, min_iou: float = QUALITY_MIN_IOU) -> Tensor:
    """Binary cross-entropy of each slot's predicted quality (B, S logits) against the BEV
    IoU of its box (``codes`` (B, S, 8), detached) with the object it overlaps best, over
    the valid slots whose best IoU is at least ``min_iou``; their mean (0 when none)."""
    logits, targets = [], []
    for i, rows, best, _ in _near_slots(codes, target_boxes, valid, min_iou):
        logits.append(quality_logits[i][rows])
        targets.append(best.to(quality_logits))
    if not logits or not sum(len(t) for t in targets):
        return quality_logits.sum() * 0.0  # still a graph: backward() runs
    return F.binary_cross_entropy_with_logits(torch.cat(logits), torch.cat(targets))


def view_rank_loss(quality_logits: Tensor, codes: Tensor, target_boxes: Sequence[Tensor],
                   valid: Tensor, min_iou: float = QUALITY_MIN_IOU, tau: float = 0.05) -> Tensor:
    """Which of an object's views is placed best: for every object with two or more valid
    slots whose boxes (``codes`` (B, S, 8), detached) overlap it best at BEV IoU >=
    ``min_iou``, the cross-entropy of the softmax of their quality logits (B, S) against the
    softmax of their IoUs / ``tau``; the mean over such objects (0 when none). The binary
    cross-entropy of ``quality_loss`` ranks objects; this ranks an object's views."""
    losses = []
    for i, rows, best, which in _near_slots(codes, target_boxes, valid, min_iou):
        for obj in torch.unique(which):
            views = (which == obj).nonzero()[:, 0]
            if len(views) < 2:
                continue
            target = torch.softmax(best[views].to(quality_logits) / tau, dim=0)
            logp = torch.log_softmax(quality_logits[i][rows[views.to(rows.device)]], dim=0)
            losses.append(-(target * logp).sum())
    if not losses:
        return quality_logits.sum() * 0.0  # still a graph: backward() runs
    return torch.stack(losses).mean()


def view_box_loss(codes: Tensor, target_boxes: Sequence[Tensor], valid: Tensor,
                  min_iou: float = QUALITY_MIN_IOU) -> Tensor:
    """Code-weighted L1 of every valid slot's box (``codes`` (B, S, 8)) against the object
    its box overlaps best, over the slots whose best BEV IoU is at least ``min_iou``
    (assigned on the detached boxes); the sum over their codes, averaged over the slots
    (0 when none). One-to-many: every view of an object is taught the object's box, where
    one-to-one matching teaches only the view already placed best (``cocmt.viewmerge``)."""
    weights = torch.tensor(CODE_WEIGHTS, dtype=codes.dtype, device=codes.device)
    errors = []
    for i, rows, _, which in _near_slots(codes, target_boxes, valid, min_iou):
        target = boxes_to_codes(target_boxes[i].to(codes)[which.to(target_boxes[i].device)])
        errors.append(((codes[i][rows] - target).abs() * weights).sum(-1))
    if not errors or not sum(len(e) for e in errors):
        return codes.sum() * 0.0  # still a graph: backward() runs
    return torch.cat(errors).mean()


@dataclass(frozen=True)
class CoCMTLossTerms:
    total: Tensor
    single: LossTerms
    cooperative: LossTerms


def deep_supervision_loss(loss: SetLoss, ego_codes: Tensor, ego_logits: Tensor, fused_codes: Tensor,
                          fused_logits: Tensor, fused_valid: Tensor, targets: Sequence[Tensor], *,
                          single_weight: float = 1.0, cooperative_weight: float = 1.0,
                          cooperative_loss: SetLoss | None = None,
                          fused_targets: Sequence[Tensor] | None = None) -> CoCMTLossTerms:
    """Synergistic deep supervision: the ego's decoder layers and every EQFormer layer,
    all against the same targets (the union of all agents' objects in the ego frame).

    ego_codes/ego_logits: (decoder layers, B, Q, .) for the B frames' ego clouds;
    fused_*: (EQFormer layers, B, S, .) with fused_valid (B, S). ``cooperative_loss``, if
    given, scores the EQFormer layers instead of ``loss``; ``fused_targets``, if given,
    are theirs instead of ``targets``.
    """
    single = loss(ego_codes, ego_logits, targets)
    cooperative = (loss if cooperative_loss is None else cooperative_loss)(
        fused_codes, fused_logits, targets if fused_targets is None else fused_targets,
        valid=fused_valid)
    return CoCMTLossTerms(total=single_weight * single.total + cooperative_weight * cooperative.total,
                          single=single, cooperative=cooperative)


def heatmap_targets(targets: Sequence[Tensor], side: int, range_xy_m: float,
                    sigma_cells: float = 1.0) -> Tensor:
    """(B, side, side) Gaussian centre heat of each frame's (M, 7) boxes; 1 at each centre's cell.

    Rows are y cells and columns x cells, as in the BEV token order.
    """
    cell = 2.0 * range_xy_m / side
    centres = (torch.arange(side, dtype=torch.float32) + 0.5) * cell - range_xy_m  # (side,)
    out = torch.zeros(len(targets), side, side)
    for b, boxes in enumerate(targets):
        if len(boxes) == 0:
            continue
        x, y = boxes[:, 0].float(), boxes[:, 1].float()
        dx = centres[None, None, :] - x[:, None, None]  # (M, 1, side)
        dy = centres[None, :, None] - y[:, None, None]  # (M, side, 1)
        heat = torch.exp(-(dx ** 2 + dy ** 2) / (2.0 * (sigma_cells * cell) ** 2))  # (M, side, side)
        out[b] = heat.amax(0)
        iy, ix, inside = centre_cells(boxes.float(), side, range_xy_m)
        out[b, iy[inside], ix[inside]] = 1.0
    return out


def heatmap_loss(logits: Tensor, targets: Sequence[Tensor], *, range_xy_m: float,
                 alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss on (B, side, side) centre logits."""
    b, side, _ = logits.shape
    heat = heatmap_targets(targets, side, range_xy_m).to(logits.device)
    return centre_focal_loss(logits, heat, alpha=alpha, beta=beta)


def centre_focal_loss(logits: Tensor, heat: Tensor, *, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss of centre logits against Gaussian ``heat``
    of the same shape (1 at each centre), normalised by the number of centres."""
    p = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    peak = heat == 1.0
    pos = -((1 - p) ** alpha * p.log())[peak].sum()
    neg = -((1 - heat) ** beta * p ** alpha * (1 - p).log())[~peak].sum()
    return (pos + neg) / max(int(peak.sum()), 1)


def dense_box_loss(codes: Tensor, targets: Sequence[Tensor], *, range_xy_m: float,
                   code_weights: Sequence[float] = CODE_WEIGHTS) -> Tensor:
    """Code-weighted L1 of each target's box against the box of the token its centre lies in.

    ``codes`` (B, side, side, 8) from :class:`cocmt.dense.CentreHead`; normalised by the
    number of targets on the grid, as CenterPoint's regression loss.
    """
    side = codes.shape[1]
    weights = codes.new_tensor(code_weights)
    total, count = codes.new_zeros(()), 0
    for i, boxes in enumerate(targets):
        boxes = boxes.to(codes.dtype)
        iy, ix, inside = centre_cells(boxes, side, range_xy_m)
        predicted = codes[i, iy[inside], ix[inside]]  # (M, 8); M may be 0
        total = total + ((predicted - boxes_to_codes(boxes[inside])).abs() * weights).sum()
        count += int(inside.sum())
    return total / max(count, 1)
