"""Model sizes, spelled once: a frozen dataclass with two presets.

``ModelConfig.paper()`` is the reference model (OPV2V sizes); ``ModelConfig.cpu()``
(the default) is the model the simulator runs and trains on a laptop-class CPU. The
reasons for each cpu size sit beside the field, as in nanoGPT's ``GPTConfig``.
Derived values are properties. Each module's ``build_*`` reads only the fields it needs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal


@dataclass(frozen=True)
class ModelConfig:
    """Every size of CoCMT (stage 1 CMT-L detector and stage 2 fusion)."""

    # ---- range (the ego/agent LiDAR sensor frame) ----
    # Fixed at 51.2 m: the simulator evaluates within 51.2 m of the ego.
    range_xy_m: float = 51.2
    # Sensor ~1.8 m above ground: ground near z = -1.8, roofs below +1 m.
    z_min_m: float = -3.0
    z_max_m: float = 1.0

    # ---- stage 1: pillars + BEV backbone ----
    # 0.8 m pillars (paper 0.4): 128 x 128 grid instead of 256 x 256 on this range;
    # the backbone's cost scales with the cell count, so this is a 4x saving, and a
    # car (4.5 x 1.8 m) still covers ~6 x 2 pillars.
    pillar_m: float = 0.8
    # 32 (paper 64): the per-point features are the largest tensor of stage 1 (5 x 40k
    # points x C), and on CPU their Linear/BN/scatter passes are memory-bound.
    pillar_channels: int = 32
    # Extra 3x3 convs after each block's stride-2 conv (paper 3/5/8); thin and shallow
    # because the backbone dominates stage-1 time on CPU.
    backbone_layers: tuple[int, int, int] = (1, 2, 2)
    backbone_channels: tuple[int, int, int] = (32, 64, 128)
    # 32 (paper 128): the stride-2 3x3 neck conv on the 3 x U concatenation dominated the
    # backbone's FLOPs (0.9 GFLOP per agent at U = 64).
    upsample_channels: int = 32
    # Width D stays 256 so a query costs on the wire what the paper's does (0.416 Mb at k=50).
    width: int = 256

    # ---- stage 1: transformer decoder ----
    # 150 queries (paper 900 over 4x the area, ~225 for this range): the scenes hold far
    # fewer than 100 vehicles within 51.2 m, messages carry k <= 64 of them, and the
    # decoder's self-attention, cross-attention and FFN costs grow with the query count.
    num_queries: int = 150
    # Where the queries start: "learned" reference points shared by every cloud (CMT, the
    # paper preset), or "heatmap": each cloud's top centre-heatmap cells with their token
    # features as content (TransFusion-L). Measured here: after 1,600 clouds of training
    # learned references gave validation AP@0.3 = 0.001; heatmap queries start on the
    # vehicles, which a CPU training budget needs.
    query_init: Literal["learned", "heatmap"] = "heatmap"
    heatmap_weight: float = 1.0      # loss weight of the centre heatmap (heatmap init only)
    # Heatmap init also starts each query's reference point on its token's own regressed
    # centre (CenterPoint's dense box), trained densely: measured here, after 8,000 clouds
    # queries started on 3.2 m cell centres still predicted boxes a median 2.0 m from their
    # vehicles (training frames), because one matched query per vehicle learns offsets slowly.
    # 3 (paper 6): each layer re-projects all 1024 BEV tokens to keys and values, the
    # largest single cost of the decoder; deep supervision still gives 3 single-agent losses.
    decoder_layers: int = 3
    heads: int = 8
    ffn_dim: int = 1024
    dropout: float = 0.1             # residual and FFN dropout, as the reference
    # 0 (paper 0.1) on the attention weights: on CPU it forces the unfused attention path
    # and its Bernoulli draws over (B, heads, Q, T) took 30 % of a training step.
    attention_dropout: float = 0.0
    head_hidden: int = 64
    # Points per query of the point refinement (cocmt/refine.py), 0 for none (the paper's
    # CMT-L has none). The 3.2 m tokens place boxes loosely: measured on the step-25,500
    # detector's matched queries (6,550 training, 1,255 validation), a residual from 48
    # points per box, fitted offline, raised the validation median IoU from 0.67 to 0.89.
    # The shipped weights add it after stage 1 (48); off by default, so configs stored
    # before it existed load as they were.
    refine_points: int = 0

    # ---- stage 1, camera agents (CMT-C, cocmt/camera_detector.py) ----
    # A camera detector beside the LiDAR one, for fleets with camera agents; its queries
    # have the same width and frame, so they enter the same fusion. Off by default, so
    # configs stored before it existed load as they were.
    camera_detector: bool = False
    # Stem and three stages (strides 2, 4, 8, 16) of the image backbone, trained from
    # scratch: thin, as the BEV backbone is, for a 2-core CPU.
    camera_channels: tuple[int, int, int, int] = (32, 64, 128, 128)
    camera_layers: tuple[int, int, int] = (1, 2, 2)
    # Depths of each token ray's position code (PETR: 64 over 1-61 m on nuScenes), to the
    # corner of the detection square (51.2 m x sqrt 2 = 72 m) and a margin.
    depth_bins: int = 16
    depth_max_m: float = 75.0
    # What scores a camera query: "decoder", its last class head (as CMT-L's queries are
    # scored); "centre", the image centre head's probability at the token that seeded it.
    # The decoder's one-to-one matching picks among a car's near-equal queries along its
    # ray almost at random, so its class head learns little ranking and scores low: alone,
    # the centre head ranks better (single-agent AP@0.3/0.5/0.7 on 100 validation frames
    # 0.082/0.026/0.010 against 0.054/0.009/0.001). But its confident boxes are often
    # misplaced, and beside LiDAR agents they displace better boxes: in a mixed fleet
    # (V2V-H, validation seeds 100-104) CoCMT's AP is higher with the decoder's scores
    # (the model card has both). The mixed fleet is what a deployment meets first.
    camera_score: Literal["decoder", "centre"] = "decoder"

    # ---- classes and classification loss ----
    num_classes: int = 1             # "vehicle" (cars, vans, trucks, buses)
    # "softmax": 2-way CE as in the CoCMT code (background weight 0.1, tuned for 900
    # queries; the paper preset); "focal": sigmoid focal as in CMT (the cpu default). With
    # 150 queries the 0.1 weight balances ~14 vehicles against ~14 effective background
    # queries: measured here, every query scored 0.70 after 1,300 training clouds, so the
    # detections had no ranking. Focal loss is indifferent to the query count.
    classification: Literal["softmax", "focal"] = "focal"

    # ---- stage 2: fusion ----
    max_agents: int = 5              # L: ego + 4 CAVs, as on OPV2V
    # N: per-agent slots of the fused sequence, as the paper trains (120): the top-k
    # sweep runs up to k = 120, and trimmed padding keeps small-k frames cheap.
    fusion_queries: int = 120
    eqformer_layers: int = 3
    proximity_m: float = 10.0        # tau of the proximity mask (paper ablation best)
    score_threshold: float = 0.2     # theta of the score mask (the reference's)
    # Post-processing keeps scores above this. The reference uses theta (0.2) for both;
    # with focal classification the fused scores run lower: on the validation frames
    # (seed 100, 60 frames, k = 50), with stage 1 at step 18,000, CoCMT AP@0.3/0.5/0.7 went
    # from 0.796/0.601/0.321 at 0.2 to 0.874/0.647/0.338 at 0.05, flat below that (earlier
    # weights: 0.520/0.313/0.081 -> 0.611/0.350/0.089); no fusion and late fusion gain
    # less (AP@0.3 0.553 -> 0.575 and 0.887 -> 0.891).
    detection_threshold: float = 0.05
    # Co-heads predict residuals on each query's reported box and score (cocmt/fusion.py)
    # instead of fresh ones. Measured on the validation frames (seed 100, 100 frames, k = 50)
    # with weights trained without it: the senders' refined boxes under the fused scores
    # reached AP@0.7 0.836 against the co-heads' own 0.792; yaw was the largest share.
    # Off by default, so configs stored before it existed load as they were.
    cohead_residual: bool = False
    # With a value, the fused detections' NMS merges each kept box with the duplicates it
    # suppresses above this BEV IoU (noisy-or score, weighted centre and size:
    # cocmt.boxes.merge_bev). None is plain NMS, the reference's; stage-1 boxes keep NMS.
    merge_iou: float | None = None
    # A fused slot's score is its fusion score ** (1 - w) x the score its sender sent ** w
    # (``cocmt.fusion.blend_sent_scores``): the co-heads' rescoring shrunk toward the
    # sender's own confidence. 0 is the reference's, the co-heads' scores alone; cosim's
    # runs take theirs from the scenario (``model.sent_score_weight``).
    sent_score_weight: float = 0.0
    use_validity_mask: bool = True
    use_proximity_mask: bool = True
    use_score_mask: bool = True
    # False: no slot attends to another (every pair blocked but itself), so the EQFormer's
    # layers read each query alone: the paper's "no EQFormer" ablation, with the same
    # MLN, co-heads and parameter count.
    eqformer_attention: bool = True
    mln_frequencies: int = 6         # 2^0 .. 2^5
    # MLN also conditions on each message's age (cocmt/mln.py), as StreamPETR's MLN takes
    # the time between frames; a fine-tune with stale messages teaches it what to do with
    # it. Off by default, so configs stored before it existed load as they were.
    mln_time: bool = False

    # Each slot's query also carries an embedding of the box and score its sender reported
    # (ego-frame centre, size, yaw), and of how far that sender's sensor was from it, added
    # before the EQFormer: attention then compares the views' refined boxes, which the
    # queries alone encode loosely (cocmt/fusion.py). Its last layer starts at zero, so a
    # model extended with it starts unchanged. Needs residual co-heads (the priors). Off by
    # default, so configs stored before it existed load as they were.
    box_embedding: bool = False
    # A localisation-quality head on the last EQFormer layer predicts each slot's BEV IoU
    # with its object, and a fused score becomes the geometric mean of the class score and
    # that quality (IoU-aware scoring, as VarifocalNet and IoU-aware RetinaNet score), so
    # well-placed boxes rank first, which is what AP@0.7 counts (cocmt/fusion.py). Off by
    # default, so configs stored before it existed load as they were.
    quality_head: bool = False
    # The last co-head refines a learned weighted mean of the sent boxes within
    # ``view_merge_radius_m`` of its slot's and sent with a score of at least
    # ``view_merge_min_score`` (its object's other views) instead of the slot's own sent
    # box (cocmt/viewmerge.py). Needs residual co-heads (the sent boxes). Off by default,
    # so configs stored before it existed load as they were.
    view_merge: bool = False
    view_merge_radius_m: float = 2.0
    view_merge_min_score: float = 0.0
    # ---- feature-map fusion (cocmt/mapfusion.py, the baselines that send BEV maps) ----
    # Detection layers fine-tuned on fused maps beside CoCMT's (``CoCMT.maps``), and one
    # learned channel compressor per ratio in ``map_ratios``. Off by default, so configs
    # stored before it existed load as they were.
    map_fusion: bool = False
    map_ratios: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for name in ("backbone_layers", "backbone_channels", "map_ratios", "camera_channels",
                     "camera_layers"):   # YAML gives lists
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        problems = []
        cells = 2 * self.range_xy_m / self.pillar_m
        if abs(cells - round(cells)) > 1e-6 or round(cells) % 8:
            problems.append(f"2*range_xy_m/pillar_m = {cells:g} must be an integer divisible by 8")
        if not self.z_max_m > self.z_min_m:
            problems.append("z_max_m must exceed z_min_m")
        if self.width % self.heads:
            problems.append("width must be divisible by heads")
        if self.query_init not in ("learned", "heatmap"):
            problems.append("query_init must be 'learned' or 'heatmap'")
        if self.query_init == "heatmap" and self.num_queries > (self.grid_size // 4) ** 2:
            problems.append("heatmap query init needs num_queries <= the BEV token count")
        if self.classification not in ("softmax", "focal"):
            problems.append("classification must be 'softmax' or 'focal'")
        for name in ("num_queries", "decoder_layers", "eqformer_layers", "max_agents",
                     "fusion_queries", "num_classes"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1")
        if self.refine_points < 0:
            problems.append("refine_points must be >= 0")
        if self.cohead_residual and self.classification != "focal":
            problems.append("cohead_residual needs classification 'focal' (a logit per class)")
        if self.box_embedding and not self.cohead_residual:
            problems.append("box_embedding needs cohead_residual (the senders' boxes)")
        if self.view_merge and not self.cohead_residual:
            problems.append("view_merge needs cohead_residual (the senders' boxes)")
        if not self.view_merge_radius_m > 0:
            problems.append(f"view_merge_radius_m must be > 0, got {self.view_merge_radius_m}")
        if self.merge_iou is not None and not 0.15 <= self.merge_iou <= 1.0:
            problems.append("merge_iou must lie in [0.15, 1] (the NMS IoU is 0.15) or be None")
        if not 0.0 <= self.sent_score_weight <= 1.0:
            problems.append(f"sent_score_weight must lie in [0, 1], got {self.sent_score_weight}")
        if len(self.camera_channels) != 4 or len(self.camera_layers) != 3:
            problems.append("camera_channels holds a stem and three stages, camera_layers three stages")
        if self.camera_score not in ("decoder", "centre"):
            problems.append("camera_score must be 'decoder' or 'centre'")
        if self.depth_bins < 1 or not self.depth_max_m > 1.0:
            problems.append("depth_bins must be >= 1 and depth_max_m > 1 (the nearest depth)")
        if len(self.backbone_layers) != 3 or len(self.backbone_channels) != 3:
            problems.append("backbone_layers and backbone_channels hold three blocks")
        if not (0.0 <= self.dropout < 1.0 and 0.0 <= self.attention_dropout < 1.0):
            problems.append("dropout and attention_dropout must be in [0, 1)")
        for ratio in self.map_ratios:
            if ratio < 1 or self.width % ratio:
                problems.append(f"map_ratios: {ratio} does not divide width {self.width}")
        if self.map_ratios and not self.map_fusion:
            problems.append("map_ratios needs map_fusion")
        if problems:
            raise ValueError("invalid ModelConfig: " + "; ".join(problems))

    # ---- derived ----
    @property
    def grid_size(self) -> int:
        """H = W: BEV cells per side."""
        return round(2 * self.range_xy_m / self.pillar_m)

    @property
    def token_grid_size(self) -> int:
        """Side of the BEV token grid (stride 4)."""
        return self.grid_size // 4

    @property
    def num_logits(self) -> int:
        """Softmax adds a background logit; focal has one logit per class."""
        return self.num_classes + 1 if self.classification == "softmax" else self.num_classes

    @property
    def bits_per_query(self) -> int:
        """Feature (D) + centre (3) + score (1), float32, as the paper counts a message
        (cosim's wire format adds the box's size and yaw: ``cosim.wire.sizes.item_bytes``)."""
        return (self.width + 3 + 1) * 32

    # ---- presets ----
    @classmethod
    def cpu(cls, **overrides: Any) -> "ModelConfig":
        return cls(**overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> "ModelConfig":
        sizes = dict(range_xy_m=102.4, pillar_m=0.4, pillar_channels=64, backbone_layers=(3, 5, 8),
                     backbone_channels=(64, 128, 256), upsample_channels=128,
                     num_queries=900, decoder_layers=6, fusion_queries=120, attention_dropout=0.1,
                     query_init="learned", classification="softmax", detection_threshold=0.2)
        sizes.update(overrides)
        return cls(**sizes)

    @classmethod
    def tiny(cls, **overrides: Any) -> "ModelConfig":
        """A few-millisecond model for tests and examples (not for detection)."""
        sizes = dict(range_xy_m=12.8, pillar_m=0.8, pillar_channels=16, backbone_layers=(0, 1, 1),
                     backbone_channels=(16, 32, 32), upsample_channels=16, width=64, num_queries=24,
                     decoder_layers=2, heads=4, ffn_dim=128, head_hidden=32, max_agents=3,
                     fusion_queries=8, eqformer_layers=2, attention_dropout=0.1)
        sizes.update(overrides)
        return cls(**sizes)

    # ---- plain data (checkpoints) ----
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {', '.join(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


PRESETS = {"cpu": ModelConfig.cpu, "paper": ModelConfig.paper, "tiny": ModelConfig.tiny}
