"""A hand-written behaviour prior used only to fill the replay buffer before SAC starts acting.

Off-policy SAC learns from whatever is in its buffer. Random actions make the first thousands
of frames almost all collisions and stand-stills, and the critic learns "moving is dangerous"
long before it sees a good drive. The prior instead drives like a plain IDM driver that reads the
policy's own observation (no privileged state): it follows the nearest object in its lane
corridor, slows before a turning junction, keeps to the lane centre, plus Gaussian noise.
It ignores junction priorities, so it still collides and waits at times: the data covers both.
"""

from __future__ import annotations

import torch
from torch import nn

from drarl_sumo.envs.common import EGO_FEATURES, OBJECT_FEATURES, ActionConfig, ObservationConfig

#: Version of the prior's behaviour. A residual policy file records it: the policy's actions are
#: the prior's plus a learned correction, so changing the prior changes every shipped policy.
#: Bump it (and keep the old behaviour loadable) whenever IDMPrior.forward changes.
PRIOR_VERSION = "idm/1"
#: Behaviours that can be rebuilt: ``idm/1`` (the default; the shipped policies use it) and the
#: experimental ``idm/2`` (idm/1 plus: a turning ego gives way, before it enters the junction, to
#: pedestrians and cyclists moving in the zone of the crossing it turns onto). Measured, prior
#: alone, right turn, 60 episodes at seed 3000: idm/1 85 % pass / 10 % collision, idm/2 82 % /
#: 7 % (+3 % stuck, 8 % timeout): not yet good enough to become the default.
PRIOR_VERSIONS = ("idm/1", "idm/2")


class IDMPrior(nn.Module):
    """``observation -> action`` in [-1, 1]^2, batched.

    Args:
        obs_cfg: the observation layout of the env.
        action_cfg: the action scaling of the env.
        desired_speed_mps: IDM desired speed [m/s].
        noise_std: standard deviation of the Gaussian noise added to both actions.
    """

    def __init__(
        self,
        obs_cfg: ObservationConfig | None = None,
        action_cfg: ActionConfig | None = None,
        desired_speed_mps: float = 11.0,
        noise_std: float = 0.25,
        version: str = PRIOR_VERSION,
    ) -> None:
        super().__init__()
        if version not in PRIOR_VERSIONS:
            raise ValueError(f"unknown prior version {version!r}; known: {PRIOR_VERSIONS}")
        self.version = version
        self.obs_cfg = obs_cfg or ObservationConfig()
        self.action_cfg = action_cfg or ActionConfig()
        self.desired = desired_speed_mps
        self.noise_std = noise_std

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        obs = observation.reshape(-1, observation.shape[-1])
        oc, ac = self.obs_cfg, self.action_cfg
        v = obs[:, 0] * oc.speed_ref_mps
        objs = obs[:, EGO_FEATURES:].reshape(obs.shape[0], oc.k_nearest, OBJECT_FEATURES)
        rx, ry = objs[..., 0] * oc.position_scale_m, objs[..., 1] * oc.position_scale_m
        rvx = objs[..., 2] * oc.speed_scale_mps
        present = objs[..., 8] > 0.5
        rvy = objs[..., 3] * oc.speed_scale_mps
        # objects in the lane corridor ahead, or crossing it: ones that reach the corridor
        # before (or about when) the ego reaches them
        in_lane = present & (rx > 0.0) & (ry.abs() < 1.5)  # the 3.2 m lane, not its kerbs
        toward = (-ry.sign() * rvy).clamp(min=0.0)  # lateral speed towards the path
        t_obj = (ry.abs() - 1.5).clamp(min=0.0) / toward.clamp(min=0.05)
        t_ego = rx / v[:, None].clamp(min=1.0)
        crossing = (
            present & (rx > 0.0) & (rx < 30.0) & (ry.abs() < 15.0) & (t_obj < t_ego + 2.0) & (toward > 0.3)
        )
        ahead = in_lane | crossing
        gap = torch.where(ahead, rx - 4.5, torch.full_like(rx, 200.0)).clamp(min=0.1)
        g, idx = gap.min(dim=1)
        lead_v = (v + rvx.gather(1, idx[:, None]).squeeze(1)).clamp(min=0.0)
        junction_m = obs[:, 5] * 50.0
        turning = obs[:, 6].abs() > 0.5
        # a left turn gives way to oncoming traffic: stop at the junction while a vehicle in the
        # opposite lane would reach it within 5 s
        left = obs[:, 6] < -0.5
        oncoming = present & (objs[..., 4] > 0.5) & (rx > 0.0) & (ry > 1.5) & (ry < 6.0) & (rvx < -2.0)
        arrival_s = rx / (-rvx).clamp(min=0.1)
        conflict = (oncoming & (arrival_s < 5.0)).any(dim=1) & left & (junction_m > 0.5) & (junction_m < 30.0)
        if self.version != "idm/1":
            # a turning ego gives way, before the junction, to pedestrians and cyclists moving in
            # the zone of the crossing it turns onto (ahead-right for a right turn, ahead-left
            # for a left one): they have priority there, and stopping later blocks the crossing
            vulnerable = present & ((objs[..., 5] > 0.5) | (objs[..., 6] > 0.5))
            moving = torch.hypot(rvx + v[:, None], rvy) > 0.3
            right = obs[:, 6] > 0.5
            jm = junction_m[:, None]
            zone_x = (rx > jm - 2.0) & (rx < jm + 14.0)
            zone_y = torch.where(right[:, None], (ry < 1.0) & (ry > -14.0), (ry > -1.0) & (ry < 16.0))
            in_zone = (vulnerable & moving & zone_x & zone_y).any(dim=1)
            conflict = conflict | (in_zone & turning & (junction_m > 0.5) & (junction_m < 25.0))
        stop_gap = (junction_m - 1.0).clamp(min=0.1)
        use_stop = conflict & (stop_gap < g)
        g = torch.where(use_stop, stop_gap, g)
        lead_v = torch.where(use_stop, torch.zeros_like(lead_v), lead_v)
        v0 = torch.where(
            turning & (junction_m < 25.0), torch.full_like(v, 6.0), torch.full_like(v, self.desired)
        )
        a_max, b = 2.0, 3.0
        s_star = 3.0 + (v * 1.5 + v * (v - lead_v) / (2.0 * (a_max * b) ** 0.5)).clamp(min=0.0)
        acc = a_max * (1.0 - (v / v0) ** 4 - (s_star / g) ** 2)
        lon = torch.where(acc >= 0, acc / ac.max_accel_mps2, acc / ac.max_decel_mps2)
        d, v_d = obs[:, 2] * 1.5, obs[:, 1] * 2.0
        lat = (-1.0 * d - 1.5 * v_d) / ac.max_lat_accel_mps2
        action = torch.stack([lon, lat], dim=-1)
        if self.noise_std > 0:
            action = action + self.noise_std * torch.randn_like(action)
        return action.clamp(-1.0, 1.0).reshape(*observation.shape[:-1], 2)


class PriorResidualNet(nn.Module):
    """Parameters ``(loc, scale)`` of the tanh-Gaussian SAC policy, built around the prior.

    ``loc(s) = atanh(prior(s)) + delta(s)``: the MLP ``delta`` corrects the prior in the
    pre-tanh space, so the policy is still an ordinary tanh-Gaussian actor (SAC's log-probs stay
    exact) whose deterministic action ``tanh(loc)`` starts out as the prior's (the last layer of
    ``delta`` is initialised to zero) and moves away from it only where the critic says so.

    Args:
        obs_dim: observation size.
        act_dim: action size (2).
        hidden: MLP widths.
        prior: a noise-free :class:`IDMPrior`.
        init_scale: initial standard deviation (pre-tanh) of the exploration noise.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], prior: IDMPrior, init_scale: float = 0.3
    ) -> None:
        super().__init__()
        from torchrl.modules import MLP

        self.body = MLP(
            in_features=obs_dim, out_features=2 * act_dim, num_cells=list(hidden), activation_class=nn.ReLU
        )
        last = [m for m in self.body.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.prior = prior
        self.scale_bias = float(torch.log(torch.expm1(torch.tensor(init_scale))))

    def delta(self, observation: torch.Tensor) -> torch.Tensor:
        """The learned correction of the prior's (pre-tanh) mean action."""
        return self.body(observation).chunk(2, dim=-1)[0]

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        delta, raw = self.body(observation).chunk(2, dim=-1)
        with torch.no_grad():
            base = torch.atanh(self.prior(observation).clamp(-0.97, 0.97))
        scale = nn.functional.softplus(raw + self.scale_bias) + 1e-4
        return base + delta, scale
