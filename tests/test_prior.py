"""The IDM behaviour prior's versions (pure torch, no SUMO)."""

from __future__ import annotations

import pytest
import torch

from drarl_sumo.envs.common import EGO_FEATURES, OBJECT_FEATURES, ObservationConfig, observation_size
from drarl_sumo.rl.prior import PRIOR_VERSION, PRIOR_VERSIONS, IDMPrior


def _obs(turn: float, junction_m: float, ped_rel: tuple[float, float, float, float] | None) -> torch.Tensor:
    """One observation: ego at 5 m/s approaching a junction, optionally one pedestrian."""
    cfg = ObservationConfig()
    o = torch.zeros(observation_size(cfg))
    o[0] = 5.0 / cfg.speed_ref_mps
    o[5] = junction_m / 50.0
    o[6] = turn
    if ped_rel is not None:
        rx, ry, rvx, rvy = ped_rel
        base = EGO_FEATURES
        o[base : base + OBJECT_FEATURES] = torch.tensor(
            [rx / 50.0, ry / 50.0, rvx / 15.0, rvy / 15.0, 0.0, 1.0, 0.0, 0.0, 1.0]
        )
    return o[None]


def test_the_default_version_is_the_one_the_shipped_policies_use() -> None:
    assert PRIOR_VERSION == "idm/1"
    assert set(PRIOR_VERSIONS) == {"idm/1", "idm/2"}
    with pytest.raises(ValueError, match="unknown prior version"):
        IDMPrior(version="idm/99")


def test_idm2_gives_way_before_a_right_turn_to_a_pedestrian_walking_at_the_exit_crossing() -> None:
    # a pedestrian on the exit arm's crossing, 12 m ahead and 3.6 m to the right, walking along
    # it (parallel to the ego's heading) at 1.2 m/s: never towards the ego's lane, so idm/1's
    # crossing test ignores it; the ego moves at 5 m/s, so the relative velocity is (-3.8, 0)
    obs = _obs(turn=1.0, junction_m=8.0, ped_rel=(12.0, -3.6, -3.8, 0.0))
    a1 = IDMPrior(noise_std=0.0, version="idm/1")(obs)[0, 0]
    a2 = IDMPrior(noise_std=0.0, version="idm/2")(obs)[0, 0]
    assert a2 < -0.3 < a1  # idm/2 brakes for the stop line, idm/1 does not see a conflict
    # without the pedestrian both versions act the same
    empty = _obs(turn=1.0, junction_m=8.0, ped_rel=None)
    assert torch.equal(
        IDMPrior(noise_std=0.0, version="idm/1")(empty), IDMPrior(noise_std=0.0, version="idm/2")(empty)
    )
