"""Checkpoints: weights + model config + format version + free-form metadata, one file.

Loaded with ``torch.load(weights_only=True)``, so a file can hold only tensors and
plain data and loading never runs pickled code. Anything missing, truncated, foreign,
of another format version or inconsistent with its own config raises
:class:`CheckpointError` (cocmt's own type; the simulator maps it to its error).
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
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


def save_checkpoint(path: str | os.PathLike, model: CoCMT, metadata: dict[str, Any] | None = None,
                    *, half: bool = False) -> None:
    """Write atomically (temporary file + rename), so a crash never leaves half a checkpoint.

    ``half`` stores floating-point weights as float16 (half the size, for shipping);
    loading always gives float32 weights.
    """
    path = Path(path)
    state = model.state_dict()
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    payload = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
               "state_dict": state, "metadata": dict(metadata or {})}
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


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Rebuild the model from the stored config and load its weights (eval mode)."""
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
    try:
        config = ModelConfig.from_dict(payload["config"])
        model = build_model(config)
        state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
        model.load_state_dict(state, strict=True)
        metadata = dict(payload["metadata"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        detail = " ".join(str(exc).split())  # load_state_dict's list of keys spans lines
        raise CheckpointError(f"{path}: inconsistent checkpoint ({detail})") from exc
    model.eval()
    return Checkpoint(model=model, config=config, metadata=metadata)
