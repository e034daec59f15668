"""Which sensor each agent carries: LiDAR, cameras or both, as shares of the connected fleet.

A vehicle's modality is a pure function of (seed, vehicle id): one uniform draw from the
named stream ("modality", id) against the shares (below the camera share: cameras; then
up to camera + both: both; else LiDAR), so every process of a run, and every frame of a
vehicle's drive, agree on it. The ego's is set apart (``ego``), or drawn the same way
("fleet").
"""

from __future__ import annotations

from cosim.core.config import ModalityConfig
from cosim.core.seeding import stream
from cosim.scene.world import WorldState

LIDAR = "lidar"
CAMERA = "camera"
BOTH = "both"


def vehicle_modality(vehicle_id: str, cfg: ModalityConfig, seed: int) -> str:
    """The sensor of one connected vehicle."""
    u = stream(seed, "modality", vehicle_id).random()
    return CAMERA if u < cfg.camera else BOTH if u < cfg.camera + cfg.both else LIDAR


def agent_modalities(world: WorldState, cfg: ModalityConfig, seed: int) -> tuple[str, ...]:
    """Each agent's sensor, ego first (``world.agents`` order)."""
    ids = [world.vehicle_ids[a] for a in world.agents]
    out = [vehicle_modality(v, cfg, seed) for v in ids]
    if cfg.ego != "fleet":
        out[0] = cfg.ego
    return tuple(out)
