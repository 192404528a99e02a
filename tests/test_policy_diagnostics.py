"""benchmarks/policy_diagnostics.py: what it reads off an observation, and its collision summary."""

from __future__ import annotations

import numpy as np
from benchmark_scripts import load_benchmark

from drarl_sumo.envs.common import EGO_FEATURES, OBJECT_FEATURES, ObservationConfig, observation_size


def _module():
    return load_benchmark("policy_diagnostics")


def _obs(speed_mps: float, objects: list[tuple[str, float, float]]) -> np.ndarray:
    """An observation with the ego's speed and objects ``(kind, x_m, y_m)`` in slot order."""
    cfg = ObservationConfig()
    obs = np.zeros(observation_size(cfg), dtype=np.float32)
    obs[0] = speed_mps / cfg.speed_ref_mps
    kinds = ("vehicle", "pedestrian", "cyclist", "static")
    for i, (kind, x, y) in enumerate(objects):
        block = obs[EGO_FEATURES + i * OBJECT_FEATURES : EGO_FEATURES + (i + 1) * OBJECT_FEATURES]
        block[0], block[1] = x / cfg.position_scale_m, y / cfg.position_scale_m
        block[4 + kinds.index(kind)] = 1.0
        block[8] = 1.0
    return obs


def test_near_means_a_pedestrian_or_cyclist_0_to_25_m_ahead_within_6_m() -> None:
    mod = _module()
    assert abs(mod.ego_speed(_obs(8.4, [])) - 8.4) < 1e-5
    assert mod.vulnerable_near(_obs(8.0, [("pedestrian", 20.0, -4.0)]))
    assert mod.vulnerable_near(_obs(8.0, [("vehicle", 5.0, 0.0), ("cyclist", 10.0, 3.0)]))
    assert not mod.vulnerable_near(_obs(8.0, [("pedestrian", 30.0, 0.0)]))  # too far
    assert not mod.vulnerable_near(_obs(8.0, [("pedestrian", -3.0, 0.0)]))  # behind
    assert not mod.vulnerable_near(_obs(8.0, [("pedestrian", 10.0, 7.0)]))  # too far across
    assert not mod.vulnerable_near(_obs(8.0, [("vehicle", 10.0, 0.0)]))


def test_the_nearest_object_and_the_collision_summary() -> None:
    mod = _module()
    assert mod.nearest_object(_obs(5.0, [])) is None
    assert mod.nearest_object(_obs(5.0, [("vehicle", 4.5, -0.7), ("pedestrian", 9.0, 2.0)])) == {
        "kind": "vehicle",
        "x_m": 4.5,
        "y_m": -0.7,
    }
    rows = [
        {"nearest": {"kind": "vehicle"}, "a_lon": [0.2, 0.95, -0.9]},
        {"nearest": {"kind": "cyclist"}, "a_lon": [0.5, -0.2]},
        {"nearest": None, "a_lon": []},
    ]
    summary = mod.summarise_collisions(rows, 200)
    assert summary == {
        "episodes": 200,
        "collisions": 3,
        "by_kind": {"cyclist": 1, "none": 1, "vehicle": 1},
        "after_full_throttle": 1,
    }
