"""The models a run fuses with, read from the scenario's ``model:`` section.

``model.checkpoint`` is the CoCMT every agent runs (stage 1 and fusion);
``model.compensated_checkpoint`` is a fusion of its own, fine-tuned on that detector
with stale messages and pose error, which ``cocmt_compensated`` fuses with;
``model.maps_checkpoint`` holds the feature-map baselines' detection layers and
compressors on that detector; ``model.camera_checkpoint`` the camera agents' CMT-C,
trained beside that detector and loaded onto it where a fleet carries cameras. Each gets the scenario's inference-time switches (masks,
thresholds, merging NMS, device), and each is refused where the scenario asks more
than the model was built for. :func:`method_models` reads those the run's methods name.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import torch

from cocmt.checkpoint import CheckpointError, load_checkpoint
from cocmt.config import ModelConfig
from cocmt.model import CoCMT, build_model
from cosim.core.config import Scenario, map_method
from cosim.core.errors import ConfigError, ModelLoadError
from cosim.scene.perception import file_hash


def load_model(scenario: Scenario) -> tuple[CoCMT, str]:
    """The scenario's checkpoint with its inference-time switches; (model, weights hash).

    A fleet with camera agents takes CMT-C from ``model.camera_checkpoint`` where the
    checkpoint holds none; the hash then covers both files."""
    path = _checkpoint_path(scenario, scenario.model.checkpoint)
    try:
        checkpoint = load_checkpoint(path)
    except CheckpointError as exc:
        raise ModelLoadError(f"model.checkpoint: {exc}") from None
    check_fits(scenario, checkpoint.config, path)
    model, digest = checkpoint.model, file_hash(path)
    if not scenario.agents.modality.default and model.camera is None:
        camera = _checkpoint_path(scenario, scenario.model.camera_checkpoint)
        try:
            model = load_checkpoint(camera, base=model).model
        except CheckpointError as exc:
            raise ModelLoadError(f"model.camera_checkpoint: {exc}") from None
        digest = f"{digest}+{file_hash(camera)}"
    if model.camera is not None and scenario.model.camera_score != "checkpoint":
        digest = f"{digest}+score {scenario.model.camera_score}"   # stage 1's scores change
    return _switched(scenario, model), digest


def load_compensated(scenario: Scenario, model: CoCMT) -> CoCMT:
    """``cocmt_compensated``'s model: ``model``'s detector with the fusion of
    ``model.compensated_checkpoint`` (fine-tuned on stale messages and pose error), under
    the same inference-time switches."""
    path = _checkpoint_path(scenario, scenario.model.compensated_checkpoint)
    try:
        checkpoint = load_checkpoint(path, base=model)   # the digest reads any device
    except CheckpointError as exc:
        raise ModelLoadError(f"model.compensated_checkpoint: {exc}") from None
    check_fits(scenario, checkpoint.config, path)
    return _switched(scenario, checkpoint.model)


def load_maps(scenario: Scenario, model: CoCMT) -> CoCMT:
    """The feature-map methods' model: ``model`` with the map detection and compressors of
    ``model.maps_checkpoint``; a ConfigError where a method names a ratio it lacks."""
    path = _checkpoint_path(scenario, scenario.model.maps_checkpoint)
    try:
        checkpoint = load_checkpoint(path, base=model)
    except CheckpointError as exc:
        raise ModelLoadError(f"model.maps_checkpoint: {exc}") from None
    if checkpoint.model.maps is None:
        raise ModelLoadError(f"model.maps_checkpoint: {path} holds no map fusion")
    check_fits(scenario, checkpoint.config, path)
    ratios = checkpoint.model.maps.ratios
    for i, name in enumerate(scenario.run.methods):
        parsed = map_method(name)
        if parsed and parsed[1] is not None and parsed[1] not in ratios:
            raise ConfigError(f"{name!r}: {path} has no x{parsed[1]} compressor (it has "
                              f"{', '.join(f'x{r}' for r in ratios) or 'none'})",
                              source=scenario.source, path=f"run.methods[{i}]")
    return _switched(scenario, checkpoint.model)


def uses_maps(methods: tuple[str, ...]) -> bool:
    """Whether a run's methods send BEV maps (its perception then keeps them)."""
    return any(map_method(name) for name in methods)


def method_models(scenario: Scenario, model: CoCMT) -> dict[str, CoCMT | None]:
    """The models besides ``model`` that the run's methods fuse with, as
    ``build_methods``' keywords: read only where a method names them."""
    methods = scenario.run.methods
    return {"compensated": load_compensated(scenario, model) if "cocmt_compensated" in methods else None,
            "maps": load_maps(scenario, model) if uses_maps(methods) else None}


def _checkpoint_path(scenario: Scenario, name: str) -> Path:
    """A checkpoint setting's file: relative to the scenario file."""
    path = Path(name)
    return path if path.is_absolute() else Path(scenario.source).resolve().parent / path


def _switched(scenario: Scenario, loaded: CoCMT) -> CoCMT:
    """``loaded``'s weights in a model with the scenario's inference-time switches, in eval
    mode on the scenario's device."""
    m = scenario.model
    changes = {"use_validity_mask": m.use_validity_mask, "use_proximity_mask": m.use_proximity_mask,
               "use_score_mask": m.use_score_mask,
               "merge_iou": None if m.merge_iou >= 1.0 else m.merge_iou,  # 1: plain NMS
               "sent_score_weight": m.sent_score_weight}
    if m.proximity_m is not None:
        changes["proximity_m"] = m.proximity_m
    if m.score_threshold is not None:
        changes["score_threshold"] = m.score_threshold
    if m.detection_threshold is not None:
        changes["detection_threshold"] = m.detection_threshold
    if m.camera_score != "checkpoint":
        changes["camera_score"] = m.camera_score
    config = dataclasses.replace(loaded.config, **changes)
    model = build_model(config)
    model.load_state_dict(loaded.state_dict())  # masks hold no weights
    model.eval()
    if m.device == "cuda":
        if not torch.cuda.is_available():
            raise ModelLoadError(f"model.device: cuda, but torch {torch.__version__} finds no "
                                 "CUDA device here")
        model.to("cuda")
    return model


def check_fits(scenario: Scenario, config: ModelConfig, checkpoint: Path | None = None) -> None:
    """Refuse a scenario that asks of the model what it was not built for (a ConfigError
    naming the scenario key and the model's value, and the ``checkpoint`` it came from).

    The fusion takes at most the model's ``max_agents`` messages (ego included), so a
    scenario that lets more CAVs send would count bits the ego could not use; fewer is
    fine (the fusion pads). The model detects within its ``range_xy_m`` of the ego, so
    AP scored over another square would count boxes it cannot see, or drop ones it
    reports.
    """
    of = f" of {checkpoint}" if checkpoint else ""
    if scenario.agents.max_agents > config.max_agents:
        raise ConfigError(f"{scenario.agents.max_agents} exceeds the model's max_agents "
                          f"{config.max_agents}{of} (the ego included)",
                          source=scenario.source, path="agents.max_agents")
    if not math.isclose(scenario.evaluation.range_m, config.range_xy_m):
        raise ConfigError(f"{scenario.evaluation.range_m:g}m is not the model's range "
                          f"{config.range_xy_m:g}m (range_xy_m){of}: it detects within "
                          f"+-{config.range_xy_m:g}m of the ego",
                          source=scenario.source, path="evaluation.range")
