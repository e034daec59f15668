"""The shipped checkpoint: the last stage's weights in float16, with every stage's record.

Training runs one stage at a time, each from the previous stage's ``model.pt`` (the
model card lists them). What ships is the last stage's weights, stored as float16 (half
the size; loaded as float32), and the metadata of every stage under a name of the
user's choosing, so a reader of the file sees the whole recipe: steps, options and data,
the data named by scenario and seed as :func:`cosim.learn.dataset.describe` gives them.
With ``part="fusion"`` only the fusion's weights ship, with the digest of the detector
they were trained on (:mod:`cocmt.checkpoint`): a fusion fine-tuned on a frozen detector
needs no second copy of it.
"""

from __future__ import annotations

from pathlib import Path

from cocmt.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cosim.core.errors import ConfigError, ModelLoadError
from cosim.core.files import writable_directory


def ship(stages: list[tuple[str, Path]], out: Path, part: str | None = None) -> Path:
    """Write ``out`` from ``stages``, (name, model.pt) in training order; the last one's
    weights ship (``part="fusion"``: its fusion's). Names must be unique; every file must
    be a checkpoint."""
    if not stages:
        raise ConfigError("ship: name at least one stage as NAME=MODEL.pt")
    names = [name for name, _ in stages]
    if len(set(names)) != len(names) or not all(names):
        raise ConfigError(f"ship: stage names must be unique and non-empty, got {names}")
    out = Path(out)
    writable_directory(out.parent)
    records = {}
    for i, (name, path) in enumerate(stages):
        # Of an earlier stage only the record ships: one from before a parameter of the
        # model existed (its file lacks it) is read all the same.
        earlier = i < len(stages) - 1
        try:
            checkpoint = load_checkpoint(path, fresh=("",) if earlier else ())
        except CheckpointError as exc:
            raise ModelLoadError(f"ship: stage {name}: {exc}") from None
        records[name] = checkpoint.metadata
    save_checkpoint(out, checkpoint.model, metadata=records, half=True, part=part)
    return out
