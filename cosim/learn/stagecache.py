"""Stage 1's share of stage-2 samples kept on disk, so runs on one frozen detector share it.

With the detector frozen, a stage-2 sample's messages depend only on the detector's
weights, the frame, its flip and how many queries each CAV sends. Computing them is
most of a fine-tune's cost (measured on 2 cores: a fine-tune runs 1.1 steps of 2 frames
a second while it computes them, 5.4 once they are read from here), so every run on the same detector (fine-tunes,
ablations, one model per row) reads them from one directory instead.

An entry is named by a SHA-256 of the detector digest (:func:`cocmt.checkpoint.detector_digest`),
the frame file's path, size and modification time, the flip and the message settings;
a changed detector or a rewritten dataset names other entries, so nothing stale is read.
Entries hold tensors only (``torch.load(weights_only=True)``) and are written atomically.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from cocmt.message import QueryMessage
from cosim.core.files import replacing

FORMAT = "cosim-stage2-detections/1"  # entries hold _Detections fields (cosim.learn.training)


class DetectionStore:
    """Stage-2 detections under ``root``, for the detector of digest ``detector``."""

    def __init__(self, root: Path, detector: str):
        self.root = Path(root) / detector[:16]
        self.root.mkdir(parents=True, exist_ok=True)
        self.detector = detector

    def path(self, frame_file: Path, flipped: bool, cav_k: int, cav_boxes: bool) -> Path:
        stat = Path(frame_file).stat()
        key = (f"{FORMAT}|{self.detector}|{Path(frame_file).resolve()}|{stat.st_size}|"
               f"{stat.st_mtime_ns}|{int(flipped)}|{cav_k}|{int(cav_boxes)}")
        return self.root / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.pt"

    def load(self, path: Path) -> dict | None:
        """The entry's fields (messages rebuilt), or None where there is none or it is unreadable."""
        if not path.is_file():
            return None
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - a torn or foreign file is recomputed, not trusted
            return None
        if payload.get("format") != FORMAT:
            return None
        fields = dict(payload["fields"])
        fields["messages"] = [QueryMessage(**{**m, "pose": m["pose"].numpy()}) for m in payload["messages"]]
        return fields

    def save(self, path: Path, messages: list[QueryMessage], **fields: torch.Tensor) -> None:
        payload = {"format": FORMAT, "fields": {k: v.detach() for k, v in fields.items()},
                   "messages": [_plain(m) for m in messages]}
        with replacing(path) as tmp:
            torch.save(payload, tmp)


def _plain(m: QueryMessage) -> dict:
    """A message as tensors and numbers (the pose as a float64 tensor)."""
    return dict(queries=m.queries.detach(), centres=m.centres.detach(), scores=m.scores.detach(),
                pose=torch.as_tensor(m.pose_matrix(), dtype=torch.float64),
                agent_id=m.agent_id, frame=m.frame,
                codes=None if m.codes is None else m.codes.detach(), age_s=float(m.age_s))
