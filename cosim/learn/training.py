"""``cosim train``: CoCMT fitted to simulated frames, resumable at any step.

Stage 1 trains the single-agent detector on every agent's own point cloud (targets:
the vehicles that agent's LiDAR hit, in its frame) with flip / rotate / scale
augmentation; from ``--init`` with ``refine_only`` it fits only the point refinement
(:mod:`cocmt.refine`) added to a trained detector. Stage 2 starts from stage-1 weights
and trains the fusion (MLN, EQFormer, co-heads) on whole frames with synergistic deep
supervision against the union of every agent's objects in the ego frame; the detector
is frozen by default
(the reference allows it, and on a CPU it makes stage 2 cheap), ``freeze_detector =
False`` trains both; with it frozen, each (frame, flip)'s stage-1 messages are kept in
memory after their first use, so later passes cost only the fusion. AdamW with linear
warm-up and cosine decay, gradient clipping, one seeded generator for data order and
augmentation.

A run directory holds ``last.pt`` (model, optimiser, scheduler, step, generator
state), rewritten atomically every ``checkpoint_every_s`` seconds and at the end,
``log.csv`` (loss, samples/s, validation AP) and ``model.pt``, the plain cocmt
checkpoint (weights + model config + data summary). ``resume=True`` continues
exactly where ``last.pt`` stopped.

Stage 3 trains the feature-map baselines' detection layers or compressors on frozen
stage-1 weights (:mod:`cosim.learn.mapstage`).
"""

from __future__ import annotations

import csv
import hashlib
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_type_hints

import numpy as np
import pandas as pd
import torch

from cocmt.checkpoint import CheckpointError
from cocmt.checkpoint import detector_digest, load_checkpoint, save_checkpoint, weights_digest
from cocmt.config import PRESETS, ModelConfig
from cocmt.evaluate import APAccumulator
from cocmt.image_backbone import STRIDE as IMAGE_STRIDE
from cocmt.image_centres import image_centre_loss, image_centre_targets
from cocmt.losses import (SetLoss, deep_supervision_loss, dense_box_loss, heatmap_loss, quality_loss,
                          view_box_loss, view_rank_loss)
from cocmt.message import QueryMessage
from cocmt.model import CoCMT, build_model
from cocmt.postprocess import drop_own_box
from cosim.core.config import bounded, build
from cosim.core.errors import ConfigError, ModelLoadError
from cosim.core.files import replacing, writable_directory
from cosim.learn.dataset import describe
from cosim.learn.frames import FrameStore, camera_sample, flip_frame, stage1_sample, stage2_sample
from cosim.learn.mapstage import map_step, validate_maps
from cosim.learn.stagecache import DetectionStore
from cosim.scene.localisation import with_error

log = logging.getLogger(__name__)

STATE_FORMAT = "cosim-train-state"


@dataclass(frozen=True)
class TrainConfig:
    """What ``cosim train`` does; ``--option KEY=VALUE`` sets a field, read by
    :func:`load_train_config` with the scenario loader's checks (types, bounds, unknown
    keys named)."""

    stage: Literal[1, 2, 3] = 1
    steps: int = bounded(2000, lo=0, hi=10**8)
    batch: int = bounded(4, lo=1, hi=4096)  # clouds (stage 1) or frames (stage 2) per step
    lr: float = bounded(2e-4, lo=0.0, hi=1.0, lo_open=True)  # reference: AdamW 2e-4, weight decay 1e-2
    weight_decay: float = bounded(1e-2, lo=0.0, hi=1.0)
    warmup_steps: int = bounded(100, lo=0, hi=10**8)
    clip_norm: float = bounded(35.0, lo=0.0, hi=1e6, lo_open=True)  # reference gradient clip
    seed: int = bounded(0, lo=0, hi=2**31 - 1)
    augment: bool = True
    freeze_detector: bool = True    # stage 2 only
    # Stage 1: which detector trains, the LiDAR's (CMT-L) or the camera agents' (CMT-C,
    # ``--model camera_detector=true``) on datasets written with cameras; the other stays
    # as built or as --init has it.
    modality: Literal["lidar", "camera"] = "lidar"
    # Stage 1 from --init: fit only the point refiner (cocmt/refine.py), everything before
    # it frozen and run without gradients. ``model`` then holds the sizes the refiner adds
    # to the --init detector's (refine_points).
    refine_only: bool = False
    # Stage 2: "detector" starts every co-head as a copy of the detector's last head with
    # zero centre offsets (a box on its aligned stage-1 centre, the stage-1 size, yaw and
    # score); "random" keeps the fusion's seeded initialisation. Measured from one stage-1
    # model, 250 steps x 2 frames each: matched L1 of steps 176-250 2.07 vs 2.36, and
    # validation AP@0.3/0.5/0.7 (20 frames) 0.561/0.323/0.067 vs 0.553/0.274/0.043.
    cohead_init: Literal["random", "detector"] = "detector"
    # Stage 2 with a frozen detector: keep each (frame, flip)'s stage-1 messages in memory
    # (about 0.6 MB per frame of 5 agents at N = 120), so later passes run only the fusion.
    cache_detector: bool = True
    # Stage 2 with a frozen detector: a directory where those messages are also kept on
    # disk (cosim/learn/stagecache.py), shared by every run on the same detector; "" keeps
    # them in memory only.
    detections_dir: str = ""
    # Stage 2: queries per CAV message (0: the fusion's N slots, as the paper trains); the
    # ego keeps N of its own. Training at the k a table is measured at also halves the
    # fused sequence (EQFormer cost grows with its square and with its length).
    cav_k: int = bounded(0, lo=0, hi=4096)
    # Stage 2: CAV messages carry each query's box (the default wire format); false trains
    # for the paper's message (``channel.codec.query_boxes: false``), centres only.
    cav_boxes: bool = True
    # Focal targets of matched queries = their box's BEV IoU with the object (the quality
    # focal loss, cocmt/losses.py) instead of 1, so scores rank boxes by placement.
    iou_targets: bool = False
    # Stage 2: every fused slot's focal target is its box's best BEV IoU with any object
    # (one-to-many, cocmt/losses.py), so NMS, not the co-heads, removes duplicates.
    quality_assign: bool = False
    # Stage 2: each object's fused slots are a bag scored by the noisy-or of their scores,
    # what the merging NMS reports (cocmt/losses.py), instead of one positive per object.
    bag_assign: bool = False
    reg_weight: float = bounded(0.25, lo=0.0, hi=1e3)  # weight of the box L1 terms (reference 0.25)
    # Weight of the box L1 in the Hungarian cost (reference 0.25, against 2 on the class
    # term): larger, and of several queries on one object the best placed is its match.
    match_reg_weight: float = bounded(0.25, lo=0.0, hi=1e3)
    # Stage 2: the ego's own box is one more target of the fused slots (not of the ego's
    # decoder, which has no points on it), so the co-heads need not learn to score the
    # CAVs' boxes of the ego down: the ego drops those anyway (evaluation.drop_self).
    own_box_target: bool = False
    # Stage 2: each step, every agent's reported pose (the ego's too) carries a Gaussian
    # error on x, y (metres) and yaw (degrees), at sigmas drawn per frame uniformly between
    # 0 and these, so the fusion learns to align queries a localisation error has moved
    # (cosim.scene.localisation applies the same error in runs). 0: exact poses.
    pose_noise_xy: float = bounded(0.0, lo=0.0, hi=10.0)
    pose_noise_yaw_deg: float = bounded(0.0, lo=0.0, hi=90.0)
    # Stage 2 message augmentation, free with the detector frozen (no stage 1 rerun): each
    # step every CAV's message is dropped with this probability, and with ``cav_k_min``
    # the others keep a k drawn uniformly in [cav_k_min, cav_k]; the targets are then the
    # objects the kept agents' LiDARs hit. 0: every CAV, every query.
    cav_dropout: float = bounded(0.0, lo=0.0, hi=1.0)
    cav_k_min: int = bounded(0, lo=0, hi=4096)
    # Stage 2 on a mixed fleet (V2V-H): the share of agents, the ego included, whose
    # message comes from their cameras through CMT-C (a model with a camera detector, on
    # datasets written with cameras), drawn per frame and agent from ``seed``, so a
    # frame's fleet is the same every pass and its messages can be kept. 0: all LiDAR.
    camera_share: float = bounded(0.0, lo=0.0, hi=1.0)
    # Stage 2: the fusion (MLN, EQFormer, co-heads) starts from the seeded initialisation
    # instead of --init's, which then lends only its detector: one fresh model per
    # ablation row, each from the same detector.
    fresh_fusion: bool = False
    # Stage 2: every EQFormer layer (and every decoder layer of the ego) pays the loss, the
    # synergistic deep supervision; false: only the last of each (the paper's ablation).
    deep_supervision: bool = True
    # Stage 2 with a quality head (``--model quality_head=true``): the weight of its loss
    # (cocmt.losses.quality_loss), and with ``quality_only`` only the head trains, every
    # other weight as --init has it (the co-heads too, whatever ``cohead_init`` says), so
    # the fused boxes and class scores are --init's and only the quality factor is new.
    quality_weight: float = bounded(1.0, lo=0.0, hi=1e3)
    # Weight of cocmt.losses.view_rank_loss beside the quality loss: the quality head also
    # taught which of an object's views is placed best. 0: off.
    quality_rank_weight: float = bounded(0.0, lo=0.0, hi=1e3)
    # Weight of cocmt.losses.view_box_loss: every view of an object taught the object's box,
    # on the merged boxes with view merging (it trains the merge's weights alone,
    # cocmt/viewmerge.py), else on the last EQFormer layer's. 0: off.
    view_box_weight: float = bounded(0.0, lo=0.0, hi=1e3)
    quality_only: bool = False
    checkpoint_every_s: float = bounded(120.0, lo=0.0, hi=1e6)
    val_every: int = bounded(250, lo=0, hi=10**8)  # steps; 0 disables
    val_frames: int = bounded(40, lo=1, hi=10**6)
    threads: int = bounded(0, lo=0, hi=1024)  # torch intra-op threads; 0 keeps torch's default
    # The forward passes' matrix products and convolutions: "bf16" runs them under CPU
    # autocast (bfloat16, fp32 accumulation; weights, gradients, optimiser and losses stay
    # fp32). Faster only where the CPU has bf16 matrix units (AMX, AVX-512 BF16):
    # ``benchmarks/bench_train.py`` measures samples/s of both on the machine at hand.
    precision: Literal["fp32", "bf16"] = "fp32"
    # Stage 3: what trains, the map fusion's detection layers or its compressors.
    map_part: Literal["detection", "compressors"] = "detection"
    model: dict = field(default_factory=dict)  # ModelConfig overrides (on --init: additions)

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError(f"--option precision={self.precision!r}: accepted fp32, bf16")
        if self.cohead_init not in ("random", "detector"):
            raise ConfigError(f"--option cohead_init={self.cohead_init!r}: accepted random, detector")
        for name in ("quality_assign", "bag_assign", "own_box_target", "pose_noise_xy",
                     "pose_noise_yaw_deg", "fresh_fusion", "detections_dir", "cav_dropout",
                     "cav_k_min", "quality_only", "camera_share"):
            if getattr(self, name) and self.stage != 2:
                raise ConfigError(f"--option {name}: only stage 2 has fused slots")
        if self.modality not in ("lidar", "camera"):
            raise ConfigError(f"--option modality={self.modality!r}: accepted lidar, camera")
        if self.modality == "camera" and (self.stage != 1 or self.refine_only):
            raise ConfigError("--option modality=camera trains stage 1's camera detector: "
                              "--stage 1, without refine_only")
        if self.map_part not in ("detection", "compressors"):
            raise ConfigError(f"--option map_part={self.map_part!r}: accepted detection, compressors")
        if self.bag_assign and self.quality_assign:
            raise ConfigError("--option bag_assign and quality_assign exclude each other")
        if self.camera_share and not self.freeze_detector:
            raise ConfigError("--option camera_share fine-tunes the fusion on a mixed fleet: it "
                              "needs the detectors frozen")
        if self.quality_only and not self.freeze_detector:
            raise ConfigError("--option quality_only trains the quality head alone: it needs the "
                              "detector frozen")


def load_train_config(options: dict[str, Any], model: dict[str, Any] | None = None) -> TrainConfig:
    """``options`` (field -> YAML value, as ``--option`` gives them) validated as a
    scenario section is; ``model`` holds the ModelConfig overrides (``--model``)."""
    if "model" in options:
        raise ConfigError("use --model KEY=VALUE for model settings", source="--option",
                          path="model")
    hints = get_type_hints(TrainConfig)
    # YAML 1.1 reads "3e-4" (no dot) as a string; a number field takes it as the number.
    options = {k: _number(v) if hints.get(k) is float else v for k, v in options.items()}
    cfg = build(TrainConfig, options, source="--option", path="")
    return replace(cfg, model=dict(model or {}))


def _number(value: Any) -> Any:
    try:
        return float(value) if isinstance(value, str) else value
    except ValueError:
        return value


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to 1, then cosine decay to 0 at ``cfg.steps``."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def train(cfg: TrainConfig, data: list[Path], out: Path, *, val: list[Path] | None = None,
          init: Path | None = None, resume: bool = False, progress: bool = False,
          stop_after_s: float | None = None) -> Path:
    """Train (or continue) one stage; returns the path of ``model.pt``."""
    store = _frames(data, "--data")
    val_store = _frames(val, "--val") if val else None
    out = writable_directory(Path(out))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    state_path = out / "last.pt"
    if resume and state_path.exists():
        model, opt, sched, step, gen, summary = _restore(state_path, cfg)
        log.info("resumed at step %d", step)
    else:
        model = _initial_model(cfg, init)
        opt, sched = _optimiser(model, cfg)
        step, gen = 0, torch.Generator().manual_seed(cfg.seed)
        summary = {"frames": len(store), "datasets": [describe(p) for p in data], "samples_seen": 0,
                   "wall_s": 0.0}
    _set_trainable(model, cfg)
    try:
        weights = dict(classification=model.config.classification, reg_weight=cfg.reg_weight,
                       match_reg_weight=cfg.match_reg_weight)
        loss_fn = SetLoss(iou_targets=cfg.iou_targets, **weights)
        coop_loss = (SetLoss(quality_assign=True, **weights) if cfg.quality_assign
                     else SetLoss(bag_assign=True, **weights) if cfg.bag_assign else None)
    except ValueError as exc:
        raise ConfigError(f"--option: {exc}") from None
    log_rows: list[dict] = []
    last_save = time.monotonic()
    started = time.monotonic()
    bar = _progress(cfg.steps, step, progress)
    cache = {} if cfg.stage == 2 and cfg.freeze_detector and cfg.cache_detector else None
    disk = None
    if cache is not None and cfg.detections_dir:
        disk = DetectionStore(writable_directory(Path(cfg.detections_dir)), detections_digest(model, cfg))
    val_names = {t: f"val_ap{int(t * 100)}" for t in APAccumulator().thresholds}
    val_columns = tuple(val_names.values()) if val_store is not None and cfg.val_every else ()
    while step < cfg.steps:
        t0 = time.perf_counter()
        order = _order(len(store), cfg, step, gen)
        model.train()
        if cfg.stage == 2 and cfg.freeze_detector:
            model.detector.eval()  # frozen: no dropout noise in the shared queries
            if model.camera is not None:
                model.camera.eval()
        if cfg.stage == 2 and cfg.quality_only:
            model.fusion.eval()    # the head reads the features inference gives it
            model.fusion.quality.train()
        if cfg.stage == 1 and cfg.refine_only:
            model.detector.eval()  # frozen up to the refiner: batch norms keep their statistics
            model.detector.refiner.train()
        if cfg.stage == 3:
            model.eval()           # the shared detector makes the maps as a sender's does
            (model.maps.detection if cfg.map_part == "detection" else model.maps.compressors).train()
        loss, parts, samples = _step(model, loss_fn, store, order, cfg, gen, cache, coop_loss, disk)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_norm)
        opt.step()
        sched.step()
        step += 1
        dt = time.perf_counter() - t0
        summary["samples_seen"] += samples
        summary["wall_s"] += dt
        row = {"step": step, "loss": float(loss.detach()), **parts, "samples_per_s": samples / dt,
               "lr": sched.get_last_lr()[0]}
        if val_store is not None and cfg.val_every and step % cfg.val_every == 0:
            aps = (validate_maps(model, val_store, cfg.val_frames) if cfg.stage == 3 else
                   validate(model, val_store, cfg.stage, cfg.val_frames, cfg.cav_k, cfg.cav_boxes,
                            cfg.modality, cfg.camera_share, cfg.seed))
            row.update({val_names[t]: v for t, v in aps.items()})
        log_rows.append(row)
        bar.set_postfix(loss=f"{row['loss']:.3f}", sps=f"{row['samples_per_s']:.1f}")
        bar.update(1)
        out_of_time = stop_after_s is not None and time.monotonic() - started > stop_after_s
        if time.monotonic() - last_save > cfg.checkpoint_every_s or step == cfg.steps or out_of_time:
            _save_state(state_path, model, opt, sched, step, gen, cfg, summary)
            _append_log(out / "log.csv", log_rows, val_columns)
            log_rows = []
            last_save = time.monotonic()
        if out_of_time:
            break
    bar.close()
    _append_log(out / "log.csv", log_rows, val_columns)
    final = out / "model.pt"
    if step >= cfg.steps:
        save_checkpoint(final, model, metadata={"stage": cfg.stage, "steps": step,
                                                "train": asdict(cfg), "data": summary})
    return final


def _frames(directories: list[Path], flag: str) -> FrameStore:
    """The frames of ``directories``; none, or a directory that is no dataset, is an error
    of ``flag``."""
    try:
        store = FrameStore(directories)
    except ConfigError as exc:
        raise ConfigError(f"{flag} {exc}") from None
    if not len(store):
        raise ConfigError(f"{flag} {' '.join(map(str, directories))}: holds no frames")
    return store


# ---------------------------------------------------------------- one step


def _step(model: CoCMT, loss_fn: SetLoss, store: FrameStore, order: np.ndarray, cfg: TrainConfig,
          gen: torch.Generator, cache: dict | None = None,
          coop_loss: SetLoss | None = None,
          disk: DetectionStore | None = None) -> tuple[torch.Tensor, dict, int]:
    rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
    # Dropout draws from torch's global generator: seed it from ours every step, so a
    # resumed run repeats the uninterrupted one exactly.
    torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
    range_m = model.config.range_xy_m
    if cfg.stage == 3:
        return map_step(model, loss_fn, store, order, cfg.map_part, cfg.augment, rng)
    if cfg.stage == 1 and cfg.modality == "camera":
        return _camera_step(model, loss_fn, store, order, cfg, rng)
    if cfg.stage == 1:
        clouds, targets = [], []
        for index in order:
            agent = int(rng.integers(store.agents[int(index)]))
            frame = store.agent_frame(int(index), agent)
            points, boxes = stage1_sample(frame, agent, range_m, rng if cfg.augment else None)
            clouds.append(torch.from_numpy(points))
            targets.append(torch.from_numpy(boxes).float())
        with _autocast(cfg):
            out = _as_fp32(model.detect(clouds))
        terms = loss_fn(out.layer_codes, out.layer_logits, targets)
        total, parts = terms.total, {"cls": terms.cls[-1], "reg": terms.reg[-1]}
        if out.heatmap is not None:
            heat = heatmap_loss(out.heatmap, targets, range_xy_m=range_m)
            dense = dense_box_loss(out.dense_codes, targets, range_xy_m=range_m)
            total = total + model.config.heatmap_weight * heat + loss_fn.reg_weight * dense
            parts["heatmap"] = float(heat.detach())
            parts["dense"] = float(dense.detach())
        return total, parts, len(clouds)
    samples = []
    for index in order:
        flipped = bool(cfg.augment and rng.random() < 0.5)
        key = (int(index), flipped)
        sample = cache.get(key) if cache is not None else None
        if sample is None:
            sample = stored_detections(model, store, key, cfg, disk)
            if cache is not None:
                cache[key] = sample
        samples.append(sample)
    if cfg.cav_dropout or cfg.cav_k_min:
        samples = [_thinned(s, cfg, rng) for s in samples]
    if cfg.pose_noise_xy or cfg.pose_noise_yaw_deg:
        samples = [replace(s, messages=_misplaced(s.messages, cfg, rng)) for s in samples]
    targets = [s.targets for s in samples]
    fused_targets = ([torch.cat([s.targets, s.own_box[None]]) for s in samples]
                     if cfg.own_box_target else targets)
    with _autocast(cfg):
        fused = _as_fp32(model.fuse_batch([s.messages for s in samples]))
    quality = None
    if fused.quality_logits is not None:
        quality = quality_loss(fused.quality_logits, fused.layer_codes[-1], fused_targets, fused.valid)
        if cfg.quality_rank_weight:
            quality = quality + cfg.quality_rank_weight * view_rank_loss(
                fused.quality_logits, fused.layer_codes[-1], fused_targets, fused.valid)
        if cfg.quality_only:  # nothing else trains: the set losses would only cost time
            return quality, {"quality": float(quality.detach())}, len(samples)
    # On a mixed fleet a batch's egos may run CMT-L or CMT-C, whose decoders output
    # different numbers of layers: the single-agent half takes the deepest layers all have.
    depth = min(len(s.ego_codes) for s in samples)
    ego_codes = torch.stack([s.ego_codes[-depth:] for s in samples], dim=1)     # (layers, B, Q, 8)
    ego_logits = torch.stack([s.ego_logits[-depth:] for s in samples], dim=1)   # (layers, B, Q, C)
    fused_codes, fused_logits = fused.layer_codes, fused.layer_logits
    if not cfg.deep_supervision:  # the last layer of each half alone
        ego_codes, ego_logits = ego_codes[-1:], ego_logits[-1:]
        fused_codes, fused_logits = fused_codes[-1:], fused_logits[-1:]
    terms = deep_supervision_loss(loss_fn, ego_codes, ego_logits, fused_codes, fused_logits,
                                  fused.valid, targets, cooperative_loss=coop_loss,
                                  fused_targets=fused_targets)
    parts = {"cls": terms.cooperative.cls[-1], "reg": terms.cooperative.reg[-1],
             "single": float(terms.single.total.detach())}
    total = terms.total
    if cfg.view_box_weight:
        boxes = fused.layer_codes[-1] if fused.merged_codes is None else fused.merged_codes
        views = view_box_loss(boxes, fused_targets, fused.valid)
        parts["views"] = float(views.detach())
        total = total + cfg.view_box_weight * views
    if quality is None:
        return total, parts, len(samples)
    parts["quality"] = float(quality.detach())
    return total + cfg.quality_weight * quality, parts, len(samples)


def _thinned(sample: _Detections, cfg: TrainConfig, rng: np.random.Generator) -> _Detections:
    """``sample`` with each CAV's message dropped at ``cfg.cav_dropout`` and the rest cut to a
    k drawn in [``cfg.cav_k_min``, their k] (messages are sorted best first); the targets
    are the objects some kept agent's LiDAR hit."""
    kept, messages = [0], [sample.messages[0]]
    for a, m in enumerate(sample.messages[1:], start=1):
        if rng.random() < cfg.cav_dropout:
            continue
        k = int(rng.integers(min(cfg.cav_k_min, m.k), m.k + 1)) if cfg.cav_k_min else m.k
        messages.append(_first(m, k))
        kept.append(a)
    seen = sample.seen[:, kept].any(dim=1)
    return replace(sample, messages=messages, targets=sample.targets[seen], seen=sample.seen[seen])


def _first(m: QueryMessage, k: int) -> QueryMessage:
    """The message's ``k`` best queries."""
    return replace(m, queries=m.queries[:k], centres=m.centres[:k], scores=m.scores[:k],
                   codes=None if m.codes is None else m.codes[:k])


def _misplaced(messages: list[QueryMessage], cfg: TrainConfig,
               rng: np.random.Generator) -> list[QueryMessage]:
    """``messages`` with each sender's pose moved by a localisation error (see
    ``TrainConfig.pose_noise_xy``): sigmas scaled by one uniform draw for the frame."""
    scale = rng.uniform(0.0, 1.0)
    sigma = scale * np.array([cfg.pose_noise_xy, cfg.pose_noise_xy, np.radians(cfg.pose_noise_yaw_deg)])
    return [replace(m, pose=with_error(m.pose_matrix(), rng.standard_normal(3) * sigma))
            for m in messages]


def _autocast(cfg: TrainConfig):
    """The forward passes' precision (``TrainConfig.precision``)."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.precision == "bf16")


def _as_fp32(output):
    """A model output (a frozen dataclass of tensors) with every floating tensor in fp32."""
    return replace(output, **{name: value.float() for name, value in vars(output).items()
                              if isinstance(value, torch.Tensor) and value.is_floating_point()})


@dataclass(frozen=True)
class _Detections:
    """Stage 1's share of one stage-2 sample: every agent's message and the ego's layers."""

    messages: list
    ego_codes: torch.Tensor     # (decoder layers, Q, 8)
    ego_logits: torch.Tensor    # (decoder layers, Q, C)
    targets: torch.Tensor       # (G, 7) ego frame
    own_box: torch.Tensor       # (7,) the ego's own vehicle, ego frame
    seen: torch.Tensor          # (G, agents) bool: which agents' LiDAR hit each target


def _camera_step(model: CoCMT, loss_fn: SetLoss, store: FrameStore, order: np.ndarray,
                 cfg: TrainConfig, rng: np.random.Generator) -> tuple[torch.Tensor, dict, int]:
    """One stage-1 step of the camera detector: a random agent's cameras per frame."""
    range_m = model.config.range_xy_m
    samples = []
    for index in order:
        agent = int(rng.integers(store.agents[int(index)]))
        samples.append(camera_sample(store.camera_frame(int(index), agent), agent, range_m,
                                     rng if cfg.augment else None))
    images, intrinsics, to_sensor = _camera_batch(samples)
    targets = [torch.from_numpy(x.targets).float() for x in samples]
    with _autocast(cfg):
        out = _as_fp32(model.detect_images(images, intrinsics, to_sensor))
    terms = loss_fn(out.layer_codes, out.layer_logits, targets)
    heat = place = out.image_heat.new_zeros(())
    _, _, hp, wp = out.image_heat.shape
    for b, x in enumerate(samples):
        wanted = image_centre_targets(targets[b][:, :3], torch.from_numpy(x.visible), intrinsics[b],
                                      to_sensor[b], height=hp, width=wp, stride=IMAGE_STRIDE,
                                      owners=torch.from_numpy(x.owners))
        h, p = image_centre_loss(out.image_heat[b], out.image_place[b], wanted)
        heat, place = heat + h / len(samples), place + p / len(samples)
    total = terms.total + model.config.heatmap_weight * heat + loss_fn.reg_weight * place
    parts = {"cls": terms.cls[-1], "reg": terms.reg[-1], "heatmap": float(heat.detach()),
             "dense": float(place.detach())}
    return total, parts, len(samples)


def _camera_batch(samples) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """CameraSamples -> CMT-C's (B, C, H, W, 3) images, (B, C, 3, 3) and (B, C, 4, 4)."""
    return tuple(torch.from_numpy(np.stack([getattr(x, name) for x in samples])).float()
                 for name in ("images", "intrinsics", "cam_to_sensor"))


def stored_detections(model: CoCMT, store: FrameStore, key: tuple[int, bool], cfg: TrainConfig,
                       disk: DetectionStore | None) -> _Detections:
    """``_stage2_detections``, read from ``disk`` where it holds them (and kept there)."""
    if disk is None:
        return _stage2_detections(model, store, key, cfg)
    path = disk.path(store.files[key[0]], key[1], cfg.cav_k, cfg.cav_boxes)
    stored = disk.load(path)
    if stored is not None:
        return _Detections(**stored)
    sample = _stage2_detections(model, store, key, cfg)
    disk.save(path, **vars(sample))
    return sample


def detections_digest(model: CoCMT, cfg: TrainConfig) -> str:
    """What a stage-2 sample's messages depend on besides the frame: the LiDAR detector,
    and on a mixed fleet the camera detector and the fleet's draw."""
    digest = detector_digest(model)
    if not cfg.camera_share:
        return digest
    key = f"{digest}|camera {weights_digest(model.camera)}|share {cfg.camera_share!r}|seed {cfg.seed}"
    return hashlib.sha256(key.encode()).hexdigest()


def camera_agents(cfg: TrainConfig, index: int, agents: int) -> np.ndarray:
    """(agents,) bool: which of frame ``index``'s agents carry cameras, the same every pass."""
    if not cfg.camera_share:
        return np.zeros(agents, bool)
    return np.random.default_rng([cfg.seed, index]).random(agents) < cfg.camera_share


def _stage2_detections(model: CoCMT, store: FrameStore, key: tuple[int, bool],
                       cfg: TrainConfig) -> _Detections:
    """One frame (mirrored when ``key[1]``) through stage 1, batched over its agents only,
    so a cached sample and a recomputed one are the same numbers. On a mixed fleet the
    camera agents' messages come from CMT-C, batched over them."""
    frame = store.frame(key[0])
    if key[1]:
        frame = flip_frame(frame)
    range_m = model.config.range_xy_m
    sample = stage2_sample(frame, range_m, model.config.max_agents)
    cameras = camera_agents(cfg, key[0], len(sample.clouds))
    if cameras.any() and model.camera is None:
        raise ConfigError("--option camera_share needs a model with a camera detector "
                          "(--init a checkpoint with CMT-C)")
    lidar = np.flatnonzero(~cameras)
    with torch.set_grad_enabled(not cfg.freeze_detector), _autocast(cfg):
        det = (_as_fp32(model.detect([torch.from_numpy(sample.clouds[a]) for a in lidar]))
               if len(lidar) else None)
        cam = (_as_fp32(model.detect_images(*_camera_batch(
            [camera_sample(frame, int(a), range_m) for a in np.flatnonzero(cameras)])))
               if cameras.any() else None)
    # each agent's (detector output, its row in that output)
    rows = np.cumsum(~cameras) - 1, np.cumsum(cameras) - 1
    sources = [(cam, int(rows[1][a])) if cameras[a] else (det, int(rows[0][a]))
               for a in range(len(cameras))]
    messages = _messages(model, sources, sample.poses, cfg.cav_k, cfg.cav_boxes, sample.ages)
    ego, row = sources[0]
    return _Detections(messages, ego.layer_codes[:, row], ego.layer_logits[:, row],
                       torch.from_numpy(sample.targets).float(),
                       torch.from_numpy(sample.own_box).float(), torch.from_numpy(sample.seen))


def _messages(model: CoCMT, det, poses: list[np.ndarray], cav_k: int,
              cav_boxes: bool, ages: list[float] | None = None) -> list[QueryMessage]:
    """Every agent's message of one frame, the ego's first, each with its capture's age;
    without ``cav_boxes`` the CAVs' lack their boxes, as the paper's message does.
    ``det`` is one detector output with a row per agent, or per agent (output, row)."""
    ages = ages or [0.0] * len(poses)
    sources = det if isinstance(det, list) else [(det, a) for a in range(len(poses))]
    messages = [replace(model.message(out, row, k=_message_k(model, a, cav_k), pose=poses[a],
                                      agent_id=a, frame=0), age_s=ages[a])
                for a, (out, row) in enumerate(sources)]
    if not cav_boxes:
        messages[1:] = [replace(m, codes=None) for m in messages[1:]]
    return messages


def _message_k(model: CoCMT, agent: int, cav_k: int) -> int:
    """Queries agent ``agent`` shares: the ego (0) all N slots, a CAV ``cav_k`` (0: N)."""
    n = model.config.fusion_queries
    return n if agent == 0 or not cav_k else min(cav_k, n)


@torch.no_grad()
def validate(model: CoCMT, store: FrameStore, stage: int, frames: int,
             cav_k: int = 0, cav_boxes: bool = True, modality: str = "lidar",
             camera_share: float = 0.0, seed: int = 0) -> dict[float, float]:
    """AP of the ego's detections (stage 1: alone, from its LiDAR or, ``modality`` camera,
    its cameras; stage 2: fused with every CAV, sending ``cav_k`` queries each, 0 for the
    fusion's N, on the mixed fleet ``camera_share`` and ``seed`` draw), its own box
    dropped as a run drops it."""
    fleet = TrainConfig(stage=2, cav_k=cav_k, cav_boxes=cav_boxes, camera_share=camera_share,
                        seed=seed) if stage == 2 and camera_share else None
    model.eval()
    acc = APAccumulator()
    count = min(frames, len(store))
    for index in np.linspace(0, len(store) - 1, count).astype(int):
        frame = store.frame(int(index))
        sample = stage2_sample(frame, model.config.range_xy_m, model.config.max_agents, targets="all")
        if modality == "camera":
            cams = camera_sample(frame, 0, model.config.range_xy_m)
            det = model.detect_images(*_camera_batch([cams]))
            acc.add(*drop_own_box(*model.single_boxes(det, 0), sample.own_box), sample.targets)
            continue
        if fleet is not None:
            messages = _stage2_detections(model, store, (int(index), False), fleet).messages
            boxes, scores = model.boxes(model.fuse(messages[0], messages[1:]))
            acc.add(*drop_own_box(boxes, scores, sample.own_box), sample.targets)
            continue
        clouds = sample.clouds if stage == 2 else sample.clouds[:1]
        det = model.detect([torch.from_numpy(p) for p in clouds])
        if stage == 1:
            boxes, scores = model.single_boxes(det, 0)
        else:
            messages = _messages(model, det, sample.poses[:len(clouds)], cav_k, cav_boxes,
                                 sample.ages)
            boxes, scores = model.boxes(model.fuse(messages[0], messages[1:]))
        acc.add(*drop_own_box(boxes, scores, sample.own_box), sample.targets)
    return acc.ap()


# ---------------------------------------------------------------- state


def _initial_model(cfg: TrainConfig, init: Path | None) -> CoCMT:
    if cfg.stage == 1 and init is not None:
        return _extended_model(cfg, init, ("detector.refiner.", "camera."))
    if cfg.stage == 1:
        sizes = dict(cfg.model)
        preset = sizes.pop("preset", "cpu")
        try:
            if preset not in PRESETS:
                raise ValueError(f"unknown preset {preset!r} (accepted: {', '.join(PRESETS)})")
            model_cfg = PRESETS[preset](**sizes)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"model settings: {exc}") from None
        return build_model(model_cfg, generator=cfg.seed)
    if init is None:
        raise ConfigError(f"stage {cfg.stage} needs --init, the stage-1 model.pt")
    if cfg.stage == 3:
        model = _extended_model(cfg, init, ("maps.", "maps.compressors.")) if cfg.model \
            else _load_init(init).model
        if model.maps is None:
            raise ConfigError("stage 3 needs a model with map fusion (--model map_fusion=true)")
        if cfg.map_part == "compressors" and not model.maps.compressors:
            raise ConfigError("--option map_part=compressors needs --model map_ratios=[R, ...]")
        return model
    if cfg.fresh_fusion:
        model = _fresh_fusion_model(cfg, init)
    else:
        model = (_extended_model(cfg, init, ("fusion.prior.", "fusion.mln.time.", "fusion.box_embed.",
                                             "fusion.quality.", "fusion.merge."))
                 if cfg.model
                 else _load_init(init).model)
    if cfg.quality_only and model.fusion.quality is None:
        raise ConfigError("--option quality_only needs a quality head (--model quality_head=true)")
    if cfg.cohead_init == "detector" and not cfg.quality_only:
        copy_detector_head(model)
    return model


def _fresh_fusion_model(cfg: TrainConfig, init: Path) -> CoCMT:
    """--init's detector under a fusion built afresh from ``cfg.seed``, with the
    ``cfg.model`` settings (see ``TrainConfig.fresh_fusion``)."""
    trained, model = _rebuilt(cfg, init)
    try:
        model.detector.load_state_dict(trained.model.detector.state_dict())
    except RuntimeError:
        raise ConfigError(f"--init {init}: the model settings change the detector") from None
    if model.fusion.prior is not None:  # the senders' reading of their queries: the detector's
        model.fusion.prior.load_state_dict(model.detector.last_head.state_dict())
    return model


def _rebuilt(cfg: TrainConfig, init: Path, fresh: tuple[str, ...] = ()):
    """(--init's checkpoint, a model of its config with the ``cfg.model`` settings, drawn
    from ``cfg.seed``); names under ``fresh`` the file lacks start as built."""
    trained = _load_init(init, fresh)
    try:
        return trained, build_model(replace(trained.config, **cfg.model), generator=cfg.seed)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"model settings: {exc}") from None


def _load_init(init: Path, fresh: tuple[str, ...] = ()):
    """The ``--init`` checkpoint; an unreadable one is the simulator's ModelLoadError."""
    try:
        return load_checkpoint(init, fresh=fresh)
    except CheckpointError as exc:
        raise ModelLoadError(str(exc)) from None


def _extended_model(cfg: TrainConfig, init: Path, fresh: tuple[str, ...]) -> CoCMT:
    """A trained model with the ``cfg.model`` settings changed: its weights, and only the
    parameters those settings add (names starting with one of ``fresh``: the point refiner
    in stage 1, the co-heads' prior head or MLN's age input in stage 2) start fresh."""
    trained, model = _rebuilt(cfg, init, fresh)
    try:
        missing, unexpected = model.load_state_dict(trained.model.state_dict(), strict=False)
    except RuntimeError as exc:  # a changed shape
        first = str(exc).split("\n\t")[1] if "\n\t" in str(exc) else str(exc)
        raise ConfigError(f"--init {init}: the model settings change trained weights ({first})") from None
    missing = set(missing) | set(trained.started)   # the file's gaps start as the settings' do
    changed = sorted(set(unexpected) | {k for k in missing if not k.startswith(fresh)})
    # each added name starts as its longest prefix says (maps.compressors. before maps.)
    added = {max((p for p in fresh if k.startswith(p)), key=len) for k in missing if k.startswith(fresh)}
    if changed:
        raise ConfigError(f"--init {init}: the model settings change trained weights ({', '.join(changed[:3])})")
    for prefix in sorted(added):  # only names under ``fresh`` can be missing here
        _START_FRESH[prefix](model)
    return model


# How the parameters an --init extension adds start, by their name prefix.
_START_FRESH = {
    "camera.": lambda m: None,   # the camera detector as built: seeded, from scratch
    "detector.refiner.": lambda m: m.detector.refiner.start_from(m.detector.heads[-1]),
    "fusion.prior.": lambda m: m.fusion.prior.load_state_dict(m.detector.last_head.state_dict()),
    "fusion.mln.time.": lambda m: None,   # built at zero: ages change nothing at the start
    "fusion.merge.": lambda m: None,      # built leaning to each slot's own box (cocmt/viewmerge.py)
    "fusion.box_embed.": lambda m: None,  # built ending in zero: it adds nothing at the start
    "fusion.quality.": lambda m: None,    # the seeded initialisation (a read-out: it moves no box)
    "maps.": lambda m: m.maps.start_from(m.detector),   # the trained detection layers
    "maps.compressors.": lambda m: None,  # the seeded initialisation
}


def copy_detector_head(model: CoCMT) -> None:
    """Every co-head <- the detector's head on the shared queries (its last decoder head, or
    the point refiner's message head), centre offsets zeroed (see ``cohead_init``). With
    residual co-heads the prior head is that head too, and every co-head output starts at
    zero, so the co-heads start out returning the senders' boxes and scores."""
    source = model.detector.last_head.state_dict()
    if model.fusion.prior is not None:
        model.fusion.prior.load_state_dict(source)
    for head in model.fusion.eqformer.heads:
        head.load_state_dict(source)
        if model.fusion.prior is not None:
            head.zero_residuals()
        else:
            head.zero_centre_offsets()


def _set_trainable(model: CoCMT, cfg: TrainConfig) -> None:
    camera = cfg.stage == 1 and cfg.modality == "camera"
    if model.camera is not None:
        for p in model.camera.parameters():
            p.requires_grad_(camera)
    frozen = (cfg.stage == 2 and cfg.freeze_detector) or camera
    refine_only = cfg.stage == 1 and cfg.refine_only
    for p in model.detector.parameters():
        p.requires_grad_(not frozen and not refine_only)
    if refine_only:
        for p in model.detector.refiner.parameters():
            p.requires_grad_(True)
    model.detector.frozen_base = refine_only
    for p in model.fusion.parameters():
        p.requires_grad_(cfg.stage == 2 and not cfg.quality_only)
    if cfg.quality_only:
        for p in model.fusion.quality.parameters():
            p.requires_grad_(True)
    if model.maps is not None:
        for name, p in model.maps.named_parameters():
            p.requires_grad_(cfg.stage == 3 and name.startswith(cfg.map_part + "."))
    if model.fusion.prior is not None:  # the sender's reading of its queries stays fixed
        for p in model.fusion.prior.parameters():
            p.requires_grad_(False)


def _optimiser(model: CoCMT, cfg: TrainConfig):
    if cfg.stage == 1 and cfg.refine_only:
        if model.detector.refiner is None:
            raise ConfigError("--option refine_only needs a model with a point refiner "
                              "(--model refine_points=N with --init)")
        params = model.detector.refiner.parameters()
    elif cfg.stage == 1 and cfg.modality == "camera":
        if model.camera is None:
            raise ConfigError("--option modality=camera needs a camera detector "
                              "(--model camera_detector=true)")
        params = model.camera.parameters()
    elif cfg.stage == 3:
        params = getattr(model.maps, cfg.map_part).parameters()
    elif cfg.stage == 2 and cfg.quality_only:
        params = model.fusion.quality.parameters()
    elif cfg.stage == 2 and cfg.freeze_detector:
        params = model.fusion.parameters()
    else:
        params = model.detector.parameters() if cfg.stage == 1 else model.parameters()
    opt = torch.optim.AdamW(list(params), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))
    return opt, sched


def _order(n: int, cfg: TrainConfig, step: int, gen: torch.Generator) -> np.ndarray:
    """The frames of one step: a seeded permutation per epoch, so resuming repeats nothing."""
    per_epoch = max(1, n // cfg.batch)
    epoch, position = divmod(step, per_epoch)
    perm = np.random.default_rng([cfg.seed, epoch]).permutation(n)
    return perm[position * cfg.batch:(position + 1) * cfg.batch]


def _save_state(path: Path, model: CoCMT, opt, sched, step: int, gen: torch.Generator,
                cfg: TrainConfig, summary: dict) -> None:
    payload = {"format": STATE_FORMAT, "model_config": model.config.to_dict(),
               "model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
               "step": step, "gen": gen.get_state(), "train": asdict(cfg), "summary": summary}
    with replacing(path) as tmp:
        torch.save(payload, tmp)


def _restore(path: Path, cfg: TrainConfig):
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if payload.get("format") != STATE_FORMAT:
            raise ValueError("not a training state")
        model = build_model(ModelConfig.from_dict(payload["model_config"]))
        model.load_state_dict(payload["model"])
    except Exception as exc:  # noqa: BLE001 - any unreadable state is the same error
        raise ModelLoadError(f"{path}: cannot resume ({exc})") from None
    if payload["train"]["stage"] != cfg.stage:
        raise ModelLoadError(f"{path}: holds stage {payload['train']['stage']}, not {cfg.stage}")
    _set_trainable(model, cfg)
    opt, sched = _optimiser(model, cfg)
    opt.load_state_dict(payload["opt"])
    sched.load_state_dict(payload["sched"])
    gen = torch.Generator()
    gen.set_state(payload["gen"])
    return model, opt, sched, int(payload["step"]), gen, payload["summary"]


def _append_log(path: Path, rows: list[dict], columns: tuple[str, ...] = ()) -> None:
    """Append rows under the file's header; ``columns`` (the validation APs) are in the
    header from the first write, since the rows that carry them come later.

    A column the header lacks rewrites the file with a wider header; earlier rows keep
    their values by position (rows are always written in header order).
    """
    if not rows:
        return
    frame = pd.DataFrame(rows)
    if not path.exists():
        header = list(frame.columns) + [c for c in columns if c not in frame.columns]
        frame.reindex(columns=header).to_csv(path, index=False)
        return
    with path.open(newline="") as f:
        old = list(csv.reader(f))
    header = old[0]
    wider = header + [c for c in frame.columns if c not in header]
    if len(wider) > len(header):
        with replacing(path) as tmp, tmp.open("w", newline="") as f:
            csv.writer(f).writerows([wider] + [r + [""] * (len(wider) - len(r)) for r in old[1:]])
    frame.reindex(columns=wider).to_csv(path, mode="a", header=False, index=False)


def _progress(total: int, start: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, unit="step", disable=not enabled, desc="train")
