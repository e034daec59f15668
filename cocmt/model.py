"""The public model: stage 1 detector + stage 2 fusion behind a few calls.

The simulator's loop, per frame::

    det = model.detect(clouds)                           # all agents, one batched forward
    msg = model.message(det, i, pose=pose, agent_id=a, frame=f, k=k)
    fused = model.fuse(ego_message, received_messages)   # ego frame
    boxes, scores = model.boxes(fused)                   # (K, 7), (K,) after post-processing
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from cocmt.camera_detector import CMTCamera, build_camera_detector
from cocmt.config import ModelConfig
from cocmt.detector import CMTDetector, DetectorOutput, build_detector
from cocmt.fusion import CooperativeFusion, FusionOutput, build_fusion
from cocmt.heads import codes_to_boxes
from cocmt.init import seeded_build
from cocmt.mapfusion import MapFusion
from cocmt.message import QueryMessage, select_top_k
from cocmt.postprocess import postprocess


class CoCMT(nn.Module):
    def __init__(self, config: ModelConfig, detector: CMTDetector, fusion: CooperativeFusion,
                 maps: MapFusion | None = None, camera: CMTCamera | None = None):
        super().__init__()
        self.config = config
        self.detector = detector
        self.fusion = fusion
        self.maps = maps    # the feature-map baselines' detection (config.map_fusion), or None
        self.camera = camera    # stage 1 of camera agents (config.camera_detector), or None

    def detect(self, clouds: Sequence[Tensor | np.ndarray]) -> DetectorOutput:
        """Stage 1 on B clouds ((P_i, 4) each, own sensor frame) in one batched forward."""
        return self.detector(clouds)

    def detect_images(self, images: Tensor, intrinsics: Tensor, cam_to_sensor: Tensor) -> DetectorOutput:
        """Stage 1 of B camera agents: (B, C, H, W, 3) images, (B, C, 3, 3) intrinsics and
        (B, C, 4, 4) camera -> sensor transforms; the outputs are in each agent's sensor frame."""
        if self.camera is None:
            raise ValueError("this model has no camera detector (ModelConfig.camera_detector)")
        return self.camera(images, intrinsics, cam_to_sensor)

    def message(self, output: DetectorOutput, index: int, *, pose: np.ndarray | Tensor,
                agent_id: str | int, frame: int, k: int | None = None) -> QueryMessage:
        """The top-``k`` queries of cloud ``index``; ``pose`` is its sensor -> world (4, 4).

        ``k`` defaults to the fusion's per-agent slots N, which is also what the ego keeps
        of its own queries; a CAV's k is set by the bandwidth budget.
        """
        k = self.config.fusion_queries if k is None else k
        return select_top_k(output, index, k, pose=pose, agent_id=agent_id, frame=frame)

    def fuse(self, ego: QueryMessage, received: Sequence[QueryMessage] = ()) -> FusionOutput:
        """Stage 2 for one frame: the ego's own message and up to L-1 received ones (B = 1)."""
        return self.fusion([[ego, *received]])

    def fuse_batch(self, frames: Sequence[Sequence[QueryMessage]]) -> FusionOutput:
        """Stage 2 for B frames, each a list of messages with the ego's own first."""
        return self.fusion(frames)

    @torch.no_grad()
    def boxes(self, fused: FusionOutput, index: int = 0, *, score_threshold: float | None = None,
              nms_iou: float = 0.15, top: int = 300) -> tuple[np.ndarray, np.ndarray]:
        """Final detections of frame ``index``: (K, 7) ego-frame boxes and (K,) scores."""
        valid = fused.valid[index]
        boxes = codes_to_boxes(fused.layer_codes[-1, index][valid]).double().cpu().numpy()
        scores = fused.scores[index][valid].double().cpu().numpy()
        threshold = self.config.detection_threshold if score_threshold is None else score_threshold
        return postprocess(boxes, scores, score_threshold=threshold, nms_iou=nms_iou, top=top,
                           range_m=self.config.range_xy_m, merge_iou=self.config.merge_iou)

    @torch.no_grad()
    def single_boxes(self, output: DetectorOutput, index: int, *, score_threshold: float | None = None,
                     nms_iou: float = 0.15, top: int = 300) -> tuple[np.ndarray, np.ndarray]:
        """Stage-1 detections of cloud ``index`` in its own sensor frame (no fusion)."""
        boxes = codes_to_boxes(output.layer_codes[-1, index]).double().cpu().numpy()
        scores = output.scores[index].double().cpu().numpy()
        threshold = self.config.detection_threshold if score_threshold is None else score_threshold
        return postprocess(boxes, scores, score_threshold=threshold, nms_iou=nms_iou, top=top,
                           range_m=self.config.range_xy_m)


def build_model(config: ModelConfig | None = None, generator: torch.Generator | int | None = None) -> CoCMT:
    """A freshly initialised CoCMT; a pure function of (config, seed)."""
    config = ModelConfig() if config is None else config
    if not isinstance(generator, torch.Generator):
        generator = torch.Generator().manual_seed(0 if generator is None else int(generator))
    detector = build_detector(config, generator)
    fusion = build_fusion(config, generator)
    maps = None
    if config.map_fusion:   # drawn last: a model without it draws the same weights
        maps = seeded_build(lambda: MapFusion(detector, config.range_xy_m, config.map_ratios),
                            generator)
        maps.start_from(detector)
    camera = build_camera_detector(config, generator) if config.camera_detector else None   # drawn last too
    return CoCMT(config, detector, fusion, maps, camera)
