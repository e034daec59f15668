"""Checkpoints: weights + model config + format version + free-form metadata, one file.

Loaded with ``torch.load(weights_only=True)``, so a file can hold only tensors and
plain data and loading never runs pickled code. Anything missing, truncated, foreign,
of another format version or inconsistent with its own config raises
:class:`CheckpointError` (cocmt's own type; the simulator maps it to its error).

A fusion checkpoint (``part="fusion"``) holds only stage 2's weights, fine-tuned on a
frozen detector, with a digest of that detector's weights: it loads onto the checkpoint
whose detector it was trained with (``base``), and onto no other. The two models then
share stage 1, so their queries (and a run's perception cache) are the same. A maps
checkpoint (``part="maps"``, the feature-map baselines' detection layers and
compressors, :mod:`cocmt.mapfusion`) is the same kind of file: it takes the base's
detector and fusion, and its maps come from that detector's BEV stage. So is a camera
checkpoint (``part="camera"``, CMT-C, :mod:`cocmt.camera_detector`): it takes the base's
LiDAR detector and fusion, which its queries enter as a LiDAR agent's do.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from cocmt.config import ModelConfig
from cocmt.model import CoCMT, build_model

FORMAT = "cocmt-checkpoint"
VERSION = 1


class CheckpointError(Exception):
    """A model checkpoint that is missing, truncated, foreign or of the wrong version."""


@dataclass(frozen=True)
class Checkpoint:
    model: CoCMT
    config: ModelConfig
    metadata: dict[str, Any]
    started: tuple[str, ...] = ()   # names the file lacked, kept as built (``fresh``)


PARTS = ("fusion", "maps", "camera")
# The config fields each part brings to its base's config (the fusion brings them all).
_PART_FIELDS = {"maps": ("map_fusion", "map_ratios"),
                "camera": ("camera_detector", "camera_channels", "camera_layers", "depth_bins",
                           "depth_max_m", "camera_score")}


def detector_digest(model: CoCMT) -> str:
    """SHA-256 of the LiDAR detector's weights and buffers (:func:`weights_digest`)."""
    return weights_digest(model.detector)


def weights_digest(module: torch.nn.Module) -> str:
    """SHA-256 of a module's weights and buffers (names, dtypes, shapes, float32 bytes)."""
    h = hashlib.sha256()
    for name, value in sorted(module.state_dict().items()):
        v = value.detach().cpu()
        v = v.float() if v.is_floating_point() else v
        h.update(f"{name}:{v.dtype}:{tuple(v.shape)};".encode())
        h.update(v.contiguous().numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, model: CoCMT, metadata: dict[str, Any] | None = None,
                    *, half: bool = False, part: str | None = None) -> None:
    """Write atomically (temporary file + rename), so a crash never leaves half a checkpoint.

    ``half`` stores floating-point weights as float16 (half the size, for shipping);
    loading always gives float32 weights. ``part="fusion"`` (``"maps"``, ``"camera"``)
    writes the fusion's (the map detection's, the camera detector's) weights only, with
    the digest of the LiDAR detector they were trained beside.
    """
    path = Path(path)
    if part is not None and part not in PARTS:
        raise ValueError(f"part must be one of {PARTS} or None, got {part!r}")
    state = model.state_dict()
    if part is not None:
        state = {k: v for k, v in state.items() if k.startswith(part + ".")}
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    payload = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
               "state_dict": state, "metadata": dict(metadata or {})}
    if part is not None:
        payload.update(part=part, detector=detector_digest(model))
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _unreadable(path: Path, exc: Exception) -> str:
    """Why torch could not read ``path``, in one line: torch's own text runs to several
    (advice on ``weights_only``, links), and what a user needs is what the file is."""
    size = path.stat().st_size
    if size == 0:
        return "empty file"
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive
        return f"{size} bytes that are no zip archive, as torch.save writes: truncated or foreign"
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return f"{type(exc).__name__}: {lines[-1] if lines else 'unreadable'}"


def load_checkpoint(path: str | os.PathLike, base: CoCMT | None = None,
                    fresh: tuple[str, ...] = ()) -> Checkpoint:
    """Rebuild the model from the stored config and load its weights (eval mode).

    A fusion or maps checkpoint needs ``base``, the model whose detector it was trained
    on: the result is ``base`` with the file's part in place of (or beside) its own. A
    whole checkpoint ignores ``base``. Parameters the file lacks whose names start with one
    of ``fresh`` keep the values the model is built with (a file from before they existed,
    continued in training); any other missing name is an inconsistent checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, foreign pickle, anything torch cannot read safely
        raise CheckpointError(f"{path}: not a readable checkpoint ({_unreadable(path, exc)})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} file")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: format version {payload.get('version')!r}, expected {VERSION}")
    part = payload.get("part")
    if part is not None and part not in PARTS:
        raise CheckpointError(f"{path}: unknown checkpoint part {part!r}")
    if part is not None and base is None:
        raise CheckpointError(f"{path}: a {part} checkpoint, which loads only onto the model "
                              "whose detector it was trained on")
    if part is not None and payload.get("detector") != detector_digest(base):
        raise CheckpointError(f"{path}: a {part} checkpoint trained on another detector "
                              f"(digest {str(payload.get('detector'))[:12]}, this model's "
                              f"{detector_digest(base)[:12]})")
    try:
        config = ModelConfig.from_dict(payload["config"])
        if part in _PART_FIELDS:  # the base's model, its fusion included, with the file's part
            config = replace(base.config, **{f: getattr(config, f) for f in _PART_FIELDS[part]})
        model = build_model(config)
        state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
        if part is not None:
            kept = {k: v for k, v in base.state_dict().items()
                    if not k.startswith(part + ".") and (part in _PART_FIELDS or k.startswith("detector."))}
            state = {**kept, **state}
        built = model.state_dict()
        started = tuple(k for k in built if k.startswith(fresh) and k not in state)
        state = {**{k: built[k] for k in started}, **state}
        model.load_state_dict(state, strict=True)
        metadata = dict(payload["metadata"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        detail = " ".join(str(exc).split())  # load_state_dict's list of keys spans lines
        raise CheckpointError(f"{path}: inconsistent checkpoint ({detail})") from exc
    model.eval()
    return Checkpoint(model=model, config=config, metadata=metadata, started=started)
