"""The trajectory CVAE: exact dynamics, the linearised density, the ELBO, training, checkpoints."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drarl_sumo.cases import EgoTrack, ObjectTracks
from drarl_sumo.errors import ConfigError
from drarl_sumo.history import Episode
from drarl_sumo.reasoning.cvae import (
    INPUT_KEYS,
    CVAEConfig,
    TrajectoryCVAE,
    UnicycleState,
    batch_from_samples,
    elbo_loss,
    evaluate,
    fit,
    future_from_samples,
    integrate_single,
    integrate_unicycle,
    kl_annealing,
    load_predictor,
    most_likely_future,
    sample_future,
    sample_paths,
    single_gaussian,
    unicycle_gaussian,
    unicycle_step,
)
from drarl_sumo.reasoning.features import KINDS, FeatureConfig, sample_features

torch.set_num_threads(1)

STATE = ("x", "y", "yaw", "vx", "vy")
DT = 0.1
SMALL = CVAEConfig(
    history_hidden=16,
    neighbour_hidden=16,
    kind_embedding=4,
    latent_values=5,
    latent_hidden=16,
    decoder_hidden=32,
    batch_size=64,
    epochs=6,
    lr=1e-2,
    lr_decay=1.0,
    kl_crossover_steps=20,
    kl_width_steps=5,
    eval_kde_samples=64,
)


# ---------------------------------------------------------------------------------- helpers


def _episode(objects: list[tuple[str, str, dict[str, np.ndarray]]], T: int, episode: int = 0) -> Episode:
    ego = {
        "x": np.full(T, -500.0),
        "y": np.full(T, -500.0),
        "yaw": np.zeros(T),
        "vx": np.zeros(T),
        "vy": np.zeros(T),
    }
    N = len(objects)
    return Episode(
        episode=episode,
        net="intersection",
        seed=1,
        worker=0,
        dt=DT,
        t0=0.0,
        ego=EgoTrack(**ego, length_m=4.5, width_m=1.8),
        objects=ObjectTracks(
            ids=tuple(o[0] for o in objects),
            kinds=tuple(o[1] for o in objects),
            **{n: np.stack([o[2][n] for o in objects]) for n in STATE},
            length_m=np.full(N, 4.5),
            width_m=np.full(N, 1.8),
            valid=np.ones((N, T), bool),
        ),
        outcome="passed",
    )


def _cv(T: int, x0: float, y0: float, speed: float, heading: float) -> dict[str, np.ndarray]:
    """A constant-velocity track (a parked object when ``speed`` is 0)."""
    t = DT * np.arange(T)
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    return {
        "x": x0 + vx * t,
        "y": y0 + vy * t,
        "yaw": np.full(T, heading),
        "vx": np.full(T, vx),
        "vy": np.full(T, vy),
    }


def _cv_samples(seed: int, episodes: int, T: int = 81) -> dict[str, np.ndarray]:
    """Samples of constant-velocity vehicles, cyclists, pedestrians and parked objects."""
    rng = np.random.default_rng(seed)
    speeds = {"vehicle": (4.0, 14.0), "cyclist": (2.0, 6.0), "pedestrian": (0.8, 1.8), "static": (0.0, 0.0)}
    parts = []
    for e in range(episodes):
        objects = []
        for i, kind in enumerate(("vehicle", "vehicle", "cyclist", "pedestrian", "pedestrian", "static")):
            lo, hi = speeds[kind]
            track = _cv(T, *rng.uniform(-30, 30, 2), rng.uniform(lo, hi), rng.uniform(-math.pi, math.pi))
            objects.append((f"o{i}", kind, track))
        f = sample_features(_episode(objects, T, episode=e))
        f["episode"] = np.full(f["object"].size, e)
        f["worker"] = np.zeros(f["object"].size, np.int64)
        parts.append(f)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@pytest.fixture(scope="module")
def data() -> dict[str, dict[str, np.ndarray]]:
    return {"train": _cv_samples(0, 8), "val": _cv_samples(1, 3)}


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("cvae")
    metrics = fit(data["train"], data["val"], SMALL, out, progress=False)
    return out, metrics


# ------------------------------------------------------------------------------- dynamics


def _f64(*values: float) -> list[torch.Tensor]:
    return [torch.tensor(v, dtype=torch.float64) for v in values]


def test_unicycle_is_exact_for_constant_acceleration() -> None:
    phi0, v0, a, dt = 0.3, 5.0, 1.5, 0.5
    controls = torch.tensor([[a, 0.0], [a, 0.0]], dtype=torch.float64)
    pos = integrate_unicycle(*_f64(phi0, v0), controls, dt)
    s = torch.tensor([dt, 2 * dt], dtype=torch.float64)
    dist = v0 * s + 0.5 * a * s**2
    want = torch.stack([dist * math.cos(phi0), dist * math.sin(phi0)], -1)
    torch.testing.assert_close(pos, want, atol=1e-12, rtol=0)


@pytest.mark.parametrize("omega", [0.4, -2.5, 1e-5, 1.999])  # 1.999 rad/s: theta = omega dt near 1
def test_unicycle_is_exact_for_constant_turn_rate(omega: float) -> None:
    phi0, v0, dt = -0.7, 6.0, 0.5
    controls = torch.tensor([[0.0, omega], [0.0, omega]], dtype=torch.float64)
    pos = integrate_unicycle(*_f64(phi0, v0), controls, dt)
    s = torch.tensor([dt, 2 * dt], dtype=torch.float64)
    r = v0 / omega
    want = torch.stack(
        [
            r * (torch.sin(phi0 + omega * s) - math.sin(phi0)),
            r * (math.cos(phi0) - torch.cos(phi0 + omega * s)),
        ],
        -1,
    )
    torch.testing.assert_close(pos, want, atol=1e-9, rtol=0)
    state, _, _ = unicycle_step(UnicycleState(*_f64(0.0, 0.0, phi0, v0)), *_f64(0.0, omega), dt)
    assert state.phi.item() == pytest.approx(phi0 + omega * dt, abs=1e-15)  # the heading always turns


def test_unicycle_matches_fine_numerical_integration_when_turning_and_braking() -> None:
    phi0, v0, dt = 1.1, 8.0, 0.5
    u = [(-2.0, 0.6), (1.0, -1.7)]
    pos = integrate_unicycle(*_f64(phi0, v0), torch.tensor(u, dtype=torch.float64), dt)
    x = y = 0.0
    phi, v, h, n = phi0, v0, 1e-5, 50_000
    want = []
    for a, w in u:
        for _ in range(n):  # midpoint rule on the exact heading and speed
            pm, vm = phi + w * h / 2, v + a * h / 2
            x, y = x + vm * math.cos(pm) * h, y + vm * math.sin(pm) * h
            phi, v = phi + w * h, v + a * h
        want.append((x, y))
    torch.testing.assert_close(pos, torch.tensor(want, dtype=torch.float64), atol=1e-8, rtol=0)


def test_linearised_covariance_is_the_jacobian_propagation() -> None:
    phi0, v0, dt = [*_f64(0.4, 6.0), 0.5]
    mean = torch.tensor([[1.0, 0.3], [-0.5, 1.9]], dtype=torch.float64)
    cov = torch.tensor([[[0.5, 0.1], [0.1, 0.04]], [[0.3, -0.02], [-0.02, 0.01]]], dtype=torch.float64)
    m, c = unicycle_gaussian(phi0, v0, mean, cov, dt)
    torch.testing.assert_close(m, integrate_unicycle(phi0, v0, mean, dt))

    def positions(flat: torch.Tensor) -> torch.Tensor:
        return integrate_unicycle(phi0, v0, flat.reshape(2, 2), dt).reshape(-1)

    J = torch.autograd.functional.jacobian(positions, mean.reshape(-1))
    full = J @ torch.block_diag(cov[0], cov[1]) @ J.T
    torch.testing.assert_close(c[0], full[:2, :2], atol=1e-12, rtol=0)
    torch.testing.assert_close(c[1], full[2:, 2:], atol=1e-12, rtol=0)


def test_single_integrator_gaussian_is_exact() -> None:
    u = torch.tensor([[1.0, -0.5], [1.2, 0.1]])
    cov = torch.tensor([[[0.04, 0.01], [0.01, 0.09]], [[0.01, 0.0], [0.0, 0.01]]])
    torch.testing.assert_close(integrate_single(u, 0.5), torch.tensor([[0.5, -0.25], [1.1, -0.2]]))
    m, c = single_gaussian(u, cov, 0.5)
    torch.testing.assert_close(m, integrate_single(u, 0.5))
    torch.testing.assert_close(c[1], (cov[0] + cov[1]) * 0.25)


# ---------------------------------------------------------------------------------- model


def test_shapes_of_every_output_for_all_kinds(data) -> None:
    samples = data["val"]
    batch = batch_from_samples(samples, gamma=2, frame_step=5)
    B, Z, G = samples["past"].shape[0], SMALL.latent_values, 2
    kinds = {KINDS[k] for k in batch["kind"].argmax(-1).tolist()}
    assert kinds == {"vehicle", "cyclist", "pedestrian", "static"}
    model = TrajectoryCVAE(SMALL)
    enc = model.encode(batch)
    assert enc.x.shape == (B, SMALL.history_hidden + SMALL.kind_embedding + SMALL.neighbour_hidden)
    assert model.p_z_x(enc).shape == (B, Z)
    assert model.q_z_xy(enc, batch["future"], batch["future_mask"]).shape == (B, Z)
    u = model.p_u_xz(enc)
    assert u.mean.shape == u.log_std.shape == (B, Z, G, 2)
    assert u.rho.shape == (B, Z, G)
    assert (u.rho.abs() < 1).all()
    mean, cov = model.p_y_xz(enc, u)
    assert mean.shape == (B, Z, G, 2)
    assert cov.shape == (B, Z, G, 2, 2)
    assert (torch.linalg.eigvalsh(cov) > 0).all()
    assert sample_paths(model, samples, 7, 0).shape == (B, 7, G, 2)
    s = sample_future(model, samples, 11, 0)
    assert s.shape == (B, 11, 2)
    assert s.dtype == torch.float32
    assert torch.isfinite(s).all()
    assert most_likely_future(model, samples).shape == (B, G, 2)
    static = batch["kind"][:, KINDS.index("static")].bool()
    assert (most_likely_future(model, samples)[static] == 0).all()  # static objects stay put
    assert s[static].abs().max() < 6 * SMALL.static_std_m
    loss, parts = elbo_loss(model, batch, 0.5)
    assert loss.dim() == 0
    assert set(parts) == {"loss", "nll", "kl", "nll_gamma", "kl_weight", "rows"}
    assert parts["rows"] == int((~static).sum())
    assert sample_future(model, {k: v[:0] for k, v in samples.items()}, 5, 0).shape == (0, 5, 2)


def test_samples_follow_the_position_gaussian_of_a_pedestrian(data) -> None:
    """Single integrator: the sampled positions have exactly the mixture's mean and covariance."""
    samples = data["val"]
    ped = np.flatnonzero(samples["kind"][:, KINDS.index("pedestrian")] == 1)[:1]
    one = {k: v[ped] for k, v in samples.items()}
    model = TrajectoryCVAE(SMALL)
    with torch.no_grad():
        enc = model.encode(batch_from_samples(one))
        p = torch.softmax(model.p_z_x(enc), -1)[0]
        mean, cov = model.p_y_xz(enc, model.p_u_xz(enc))
    m, c = mean[0, :, -1].double(), cov[0, :, -1].double()
    mix_mean = (p[:, None] * m).sum(0)
    mix_cov = (p[:, None, None] * (c + m[:, :, None] * m[:, None, :])).sum(0) - torch.outer(
        mix_mean, mix_mean
    )
    s = sample_future(model, one, 40_000, 3)[0].double()
    torch.testing.assert_close(
        s.mean(0), mix_mean, atol=4 * math.sqrt(mix_cov.diagonal().max() / 40_000), rtol=0
    )
    torch.testing.assert_close(torch.cov(s.T), mix_cov, atol=0.05 * mix_cov.diagonal().max().item(), rtol=0)


def test_kl_is_non_negative_and_the_annealing_schedule_rises(data) -> None:
    batch = batch_from_samples(data["val"], gamma=2, frame_step=5)
    for seed in range(3):
        _, parts = elbo_loss(TrajectoryCVAE(dataclasses.replace(SMALL, seed=seed)), batch, 1.0)
        assert parts["kl"] >= 0.0
    _, zero = elbo_loss(TrajectoryCVAE(SMALL), batch, 0.0)
    _, one = elbo_loss(TrajectoryCVAE(SMALL), batch, 1.0)
    assert zero["loss"] == pytest.approx(zero["nll"])
    assert one["loss"] == pytest.approx(one["nll"] + one["kl"], rel=1e-5)

    cfg = CVAEConfig(kl_start=0.1, kl_end=1.0, kl_crossover_steps=100, kl_width_steps=10)
    betas = [kl_annealing(cfg, s) for s in range(0, 400, 5)]
    assert all(b1 <= b2 for b1, b2 in itertools.pairwise(betas))
    assert betas[0] == pytest.approx(0.1, abs=1e-4)
    assert betas[-1] == pytest.approx(1.0, abs=1e-6)
    assert kl_annealing(cfg, 100) == pytest.approx(0.55)
    assert kl_annealing(cfg, 10**9) == pytest.approx(1.0)  # no overflow far out
    lin = dataclasses.replace(cfg, kl_schedule="linear")
    assert [kl_annealing(lin, s) for s in (0, 90, 95, 100, 110, 500)] == pytest.approx(
        [0.1, 0.1, 0.325, 0.55, 1.0, 1.0]
    )
    assert kl_annealing(dataclasses.replace(cfg, kl_schedule="constant"), 0) == 1.0


def test_future_from_samples_finds_the_intermediate_step(data) -> None:
    s = data["val"]
    fut = future_from_samples(s, frame_step=5, gamma=2)
    np.testing.assert_array_equal(fut[:, -1], s["target"])
    known = np.isfinite(fut[:, 0]).all(-1)
    assert known.mean() > 0.8  # all but each track's last sample
    # constant velocity: half of the displacement at gamma
    np.testing.assert_allclose(fut[known, 0], 0.5 * s["target"][known], atol=1e-4)


# ------------------------------------------------------------------------------- training


def test_training_lowers_the_loss_and_beats_constant_position(trained) -> None:
    out, metrics = trained
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(1, SMALL.epochs + 1))
    assert rows[-1]["step"] >= 30
    assert rows[-1]["train_nll"] < rows[0]["train_nll"] - 2.0
    assert rows[-1]["val_nll_gamma"] < rows[0]["val_nll_gamma"]
    assert rows[-1]["kl_weight"] > 0.9
    for name in ("predictor.pt", "loss_curve.png", "config.json", "eval.json"):
        assert (out / name).stat().st_size > 0
    base = metrics["fde_constant_position"]
    assert metrics["samples"] > 100
    assert metrics["ade_best_of_20"] < 0.2 * base
    assert metrics["fde_most_likely"] < 0.3 * base
    assert metrics["fde_best_of_20"] <= metrics["fde_most_likely"] + 1e-6
    assert math.isfinite(metrics["nll_gamma"])
    assert math.isfinite(metrics["kde_nll_gamma"])
    assert set(metrics["per_kind"]) == {"vehicle", "cyclist", "pedestrian", "static"}
    payload = torch.load(out / "predictor.pt", weights_only=True)
    assert payload["config"] == SMALL.to_json()
    assert payload["features"] == FeatureConfig().to_json()


def test_save_load_round_trip_gives_identical_samples(trained, data) -> None:
    out, metrics = trained
    model = load_predictor(out / "predictor.pt")
    assert model.config == SMALL
    assert model.features == FeatureConfig()
    assert model.metrics["samples"] == metrics["samples"]
    again = load_predictor(out / "predictor.pt")
    a = sample_future(model, data["val"], 50, 7)
    torch.testing.assert_close(a, sample_future(again, data["val"], 50, 7), atol=0, rtol=0)
    assert evaluate(model, data["val"]) == {k: v for k, v in metrics.items() if k != "train_seconds"}


def test_sample_future_is_deterministic_for_a_generator_seed(trained, data) -> None:
    model = load_predictor(trained[0] / "predictor.pt")
    a = sample_future(model, data["val"], 30, torch.Generator().manual_seed(5))
    b = sample_future(model, data["val"], 30, torch.Generator().manual_seed(5))
    c = sample_future(model, data["val"], 30, 6)
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.equal(a, c)


def test_fit_is_deterministic(data, tmp_path: Path) -> None:
    cfg = dataclasses.replace(SMALL, epochs=1, eval_kde_samples=0)
    small = {k: v[:150] for k, v in data["train"].items()}
    m1 = fit(small, data["val"], cfg, tmp_path / "a", progress=False)
    m2 = fit(small, data["val"], cfg, tmp_path / "b", progress=False)
    w1 = torch.load(tmp_path / "a" / "predictor.pt", weights_only=True)["state_dict"]
    w2 = torch.load(tmp_path / "b" / "predictor.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    m1.pop("train_seconds")
    m2.pop("train_seconds")
    assert m1 == m2


def test_an_interrupted_fit_resumes_to_the_same_weights(data, tmp_path: Path) -> None:
    cfg = dataclasses.replace(SMALL, epochs=3, eval_kde_samples=0)
    small = {k: v[:200] for k, v in data["train"].items()}
    fit(small, data["val"], cfg, tmp_path / "whole", progress=False)
    # "interrupted" after 1 epoch, then resumed (and extended) to 3
    fit(small, data["val"], dataclasses.replace(cfg, epochs=1), tmp_path / "parts", progress=False)
    fit(small, data["val"], cfg, tmp_path / "parts", progress=False, resume=True)
    w1 = torch.load(tmp_path / "whole" / "predictor.pt", weights_only=True)["state_dict"]
    w2 = torch.load(tmp_path / "parts" / "predictor.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    rows = (tmp_path / "parts" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["epoch"] for r in rows] == [1, 2, 3]
    # a checkpoint written before a setting existed resumes (the setting at its default)
    ck_path = tmp_path / "parts" / "checkpoint.pt"
    ck = torch.load(ck_path, weights_only=True)
    del ck["config"]["marginal_weight"]
    torch.save(ck, ck_path)
    fit(
        small,
        data["val"],
        dataclasses.replace(cfg, epochs=4),
        tmp_path / "parts",
        progress=False,
        resume=True,
    )
    assert len((tmp_path / "parts" / "metrics.jsonl").read_text().splitlines()) == 4
    with pytest.raises(ConfigError, match="other settings"):
        fit(
            small,
            data["val"],
            dataclasses.replace(cfg, lr=0.5),
            tmp_path / "parts",
            progress=False,
            resume=True,
        )


# --------------------------------------------------------------------------------- errors


def test_bad_inputs_raise_named_errors(data, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="latent_values"):
        CVAEConfig(latent_values=1)
    with pytest.raises(ConfigError, match="kl_schedule"):
        CVAEConfig(kl_schedule="cosine")
    with pytest.raises(ConfigError, match="frames"):
        CVAEConfig.from_json({"frames": 3})
    assert CVAEConfig.from_json(json.loads(json.dumps(SMALL.to_json()))) == SMALL
    bad = {k: data["val"][k] for k in INPUT_KEYS} | {"past": data["val"]["past"][:, :, :5]}
    with pytest.raises(ConfigError, match="past"):
        sample_future(TrajectoryCVAE(SMALL), bad, 3)
    with pytest.raises(ConfigError, match="num_samples"):
        sample_future(TrajectoryCVAE(SMALL), data["val"], 0)
    with pytest.raises(ConfigError, match="gamma"):
        fit(data["train"], data["val"], SMALL, tmp_path, features=FeatureConfig(gamma=3), progress=False)
    (tmp_path / "x.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match=r"x\.pt"):
        load_predictor(tmp_path / "x.pt")
