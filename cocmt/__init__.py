"""CoCMT: object-query cooperative perception (stage 1 CMT-L detector, stage 2 EQFormer fusion).

Shape glossary, used in every shape comment and assert of the package:

    B      batch (point clouds in stage 1, frames in stage 2)
    A      agents in a frame (ego + CAVs); L is the maximum, the padded agent count
    Q      queries of the stage-1 decoder; k queries in a message; N slots an agent
           may fill; S slots of the fused sequence (a frame's messages end to end;
           L * N with the validity mask off)
    D      width (256)
    N      pillars (in the pillar encoder only)
    P      points (per pillar in the reference; this encoder scatters points without a cap)
    H x W  BEV grid (cells of pillar_m); tokens T = H/4 * W/4 at stride 4
    C      class logits (num_classes + 1 for softmax, num_classes for focal)

Coordinates: x forward, y left, z up, metres; yaw radians CCW from +x. Boxes (.., 7) are
x, y, z, l, w, h, yaw; box codes (.., 8) are x, y, z, log l, log w, log h, sin, cos.
Boolean masks: True = blocked.

Public API::

    cfg = ModelConfig.cpu()            # or ModelConfig.paper(); ModelConfig() == cpu
    model = build_model(cfg, seed)     # CoCMT(detector, fusion)
    det = model.detect(clouds)         # DetectorOutput
    msg = model.message(det, i, pose=T_sensor_to_world, agent_id=..., frame=..., k=50)
    fused = model.fuse(ego_msg, received)   # FusionOutput
    boxes, scores = model.boxes(fused)      # numpy (K, 7), (K,) in the ego frame
"""

from cocmt.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from cocmt.config import ModelConfig
from cocmt.detector import CMTDetector, DetectorOutput, build_detector
from cocmt.fusion import CooperativeFusion, FusionOutput, build_fusion
from cocmt.message import QueryMessage, select_top_k
from cocmt.model import CoCMT, build_model

_TRAINING = ("CoCMTLossTerms", "LossTerms", "SetLoss", "deep_supervision_loss")


def __getattr__(name: str):
    """The losses on first use: they bring SciPy's assignment solver, which inference
    (every run and sweep point) never needs."""
    if name in _TRAINING:
        from cocmt import losses

        return getattr(losses, name)
    raise AttributeError(f"module 'cocmt' has no attribute {name!r}")

__all__ = [
    "Checkpoint", "CheckpointError", "CMTDetector", "CoCMT", "CoCMTLossTerms", "CooperativeFusion",
    "DetectorOutput", "FusionOutput", "LossTerms", "ModelConfig", "QueryMessage", "SetLoss",
    "build_detector", "build_fusion", "build_model", "deep_supervision_loss", "load_checkpoint",
    "save_checkpoint", "select_top_k",
]
