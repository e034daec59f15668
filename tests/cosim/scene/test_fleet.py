"""Which sensor each agent carries: seeded per vehicle, in the shares the scenario names."""

from __future__ import annotations

import numpy as np

from cosim.core.config import ModalityConfig
from cosim.scene.fleet import CAMERA, LIDAR, agent_modalities, vehicle_modality


def test_shares_are_kept_and_a_vehicle_keeps_its_sensor():
    cfg = ModalityConfig(lidar=0.7, camera=0.3)
    ids = [f"flow.{i}" for i in range(4000)]
    drawn = [vehicle_modality(v, cfg, seed=3) for v in ids]
    assert abs(np.mean([m == CAMERA for m in drawn]) - 0.3) < 0.03
    assert drawn == [vehicle_modality(v, cfg, seed=3) for v in ids]          # pure
    assert drawn != [vehicle_modality(v, cfg, seed=4) for v in ids]          # the seed draws
    assert all(vehicle_modality(v, ModalityConfig(), 3) == LIDAR for v in ids[:50])
    everyone = ModalityConfig(lidar=0.0, camera=1.0)
    assert all(vehicle_modality(v, everyone, 3) == CAMERA for v in ids[:50])


def test_the_ego_takes_its_own_setting_unless_drawn_with_the_fleet():
    class World:
        vehicle_ids = ("a", "b", "c")
        agents = (1, 0, 2)
    cameras = ModalityConfig(lidar=0.0, camera=1.0)
    assert agent_modalities(World(), cameras, 0) == (LIDAR, CAMERA, CAMERA)
    assert agent_modalities(World(), ModalityConfig(lidar=0.0, camera=1.0, ego="fleet"), 0) == (CAMERA,) * 3
    assert agent_modalities(World(), ModalityConfig(ego="camera"), 0) == (CAMERA, LIDAR, LIDAR)


def test_a_share_with_both_sensors_comes_between_cameras_and_lidar():
    from cosim.scene.fleet import BOTH

    ids = [f"flow.{i}" for i in range(4000)]
    cfg = ModalityConfig(lidar=0.5, camera=0.3, both=0.2)
    drawn = [vehicle_modality(v, cfg, seed=3) for v in ids]
    shares = {m: np.mean([d == m for d in drawn]) for m in (LIDAR, CAMERA, BOTH)}
    assert abs(shares[BOTH] - 0.2) < 0.03 and abs(shares[CAMERA] - 0.3) < 0.03
    # adding a both share leaves every camera car a camera car
    cameras_only = [vehicle_modality(v, ModalityConfig(lidar=0.7, camera=0.3), seed=3) for v in ids]
    assert [d == CAMERA for d in drawn] == [d == CAMERA for d in cameras_only]
    assert ModalityConfig(lidar=0.5, both=0.5).all_lidar and not ModalityConfig(lidar=0.5, both=0.5).default
    assert not ModalityConfig(lidar=0.0, both=1.0, ego="camera").all_lidar
    assert ModalityConfig(lidar=0.5, camera=0.2, both=0.2).problem()[1].startswith("the shares must add up to 1")
