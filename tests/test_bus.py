"""The key space and the session configs of the service (no network needed)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from drarl_sumo.cli_service import serve_config
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.service import bus


def test_keys_follow_the_design_key_space() -> None:
    assert bus.ingest_key("av-7", "case-1") == "drarl/ingest/av-7/case-1"
    # a case is (vehicle, id) everywhere, as in its upload key
    assert bus.case_event_key("av-7", "case-1") == "drarl/events/cases/av-7/case-1"
    assert bus.reason_event_key("av-7", "case-1") == "drarl/events/reasons/av-7/case-1"
    assert bus.reason_key("av-7", "case-1") == "drarl/reasons/av-7/case-1"
    assert bus.reasons_of_case_id("case-1") == "drarl/reasons/*/case-1"
    assert bus.retry_key("av-7", "case-1") == "drarl/admin/retry/av-7/case-1"
    assert bus.work_done_key("av-7", "case-1") == "drarl/work/done/av-7/case-1"
    assert bus.STATUS == "drarl/status"
    assert bus.alive_key("reasoner", "host-12") == "drarl/alive/reasoner/host-12"


@pytest.mark.parametrize("bad", ["../etc", "a/b", "*", "**", "", "x" * 200, "a b", "$*"])
def test_ids_that_could_escape_a_key_or_a_path_are_refused(bad: str) -> None:
    with pytest.raises(CaseFormatError, match="case_id"):
        bus.ingest_key("av-1", bad)
    with pytest.raises(CaseFormatError, match="vehicle_id"):
        bus.ingest_key(bad, "case-1")


def test_parsing_keys() -> None:
    assert bus.parse_ingest_key("drarl/ingest/av-1/case-9") == ("av-1", "case-9")
    with pytest.raises(ConfigError, match="not drarl/ingest"):
        bus.parse_ingest_key("drarl/ingest/av-1")
    assert bus.parse_case_key("drarl/reasons/av-1/case-9", "reasons") == ("av-1", "case-9")
    assert bus.parse_case_key("drarl/reasons/*/*", "reasons") == (None, None)  # a listing
    assert bus.parse_case_key("drarl/reasons/**", "reasons") == (None, None)
    assert bus.parse_case_key("drarl/reasons/av-1/*", "reasons") == ("av-1", None)
    assert bus.parse_case_key("drarl/reasons/*/case-9", "reasons") == (None, "case-9")
    assert bus.parse_case_key("drarl/work/done/av-1/c-1", "work/done") == ("av-1", "c-1")
    with pytest.raises(ConfigError, match=r"not drarl/reasons/\{vehicle_id\}/\{case_id\}"):
        bus.parse_case_key("drarl/reasons/case-9", "reasons")
    with pytest.raises(CaseFormatError, match="vehicle_id"):
        bus.parse_case_key("drarl/reasons/.hidden/case-9", "reasons")
    assert bus.parse_alive_key("drarl/alive/reasoner/h-1") == ("reasoner", "h-1")
    assert bus.parse_alive_key("drarl/status") is None
    assert bus.parse_parameters("verdict=casual;limit=5;flag") == {
        "verdict": "casual",
        "limit": "5",
        "flag": "",
    }


def test_bus_config_builds_the_zenoh_config(monkeypatch) -> None:
    monkeypatch.delenv(bus.USER_ENV, raising=False)
    monkeypatch.delenv(bus.PASSWORD_ENV, raising=False)
    conf = bus.BusConfig(mode="client", connect=("tcp/127.0.0.1:17001",)).zenoh_config()
    got = json.loads(conf.get_json("connect/endpoints"))
    assert got == ["tcp/127.0.0.1:17001"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False  # off unless asked for
    assert json.loads(conf.get_json("mode")) == "client"
    monkeypatch.setenv(bus.USER_ENV, "svc")
    monkeypatch.setenv(bus.PASSWORD_ENV, "s3cret")
    with_creds = bus.BusConfig(mode="client").zenoh_config()
    assert json.loads(with_creds.get_json("transport/auth/usrpwd/user")) == "svc"


def test_bus_config_errors_name_the_setting(tmp_path) -> None:
    with pytest.raises(ConfigError, match="mode"):
        bus.BusConfig(mode="server")
    with pytest.raises(ConfigError, match="endpoint"):
        bus.BusConfig(listen=("localhost",))
    with pytest.raises(ConfigError, match="both user and password"):
        bus.BusConfig(user="a")
    with pytest.raises(ConfigError, match="no such file"):
        bus.BusConfig(config_file=tmp_path / "none.json5").zenoh_config()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ scouting: { multicast: { enable: true } } }")  # a typo zenoh refuses
    with pytest.raises(ConfigError, match=r"bad\.json5"):
        bus.BusConfig(config_file=bad).zenoh_config()


def _args(**kw) -> argparse.Namespace:
    base = {
        "config": None,
        "role": None,
        "listen": None,
        "connect": None,
        "zenoh_config": None,
        "mode": None,
        "data": None,
        "predictor": None,
        "max_upload_mb": None,
        "allow_no_crc": False,
    }
    return argparse.Namespace(**(base | kw))


def test_serve_defaults_are_the_embedded_loopback_router() -> None:
    cfg = serve_config(_args())
    assert cfg.role == "all"
    assert cfg.bus.mode == "router"
    assert cfg.bus.listen == (bus.DEFAULT_ENDPOINT,)
    # the embedded router caps one message at the upload limit plus 16 MiB (zenoh: 1 GiB)
    assert cfg.bus.extra == {"transport/link/rx/max_message_size": (64 + 16) * 2**20}
    conf = cfg.bus.zenoh_config()
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == (64 + 16) * 2**20
    assert cfg.allow_no_crc is False
    assert serve_config(_args(allow_no_crc=True)).allow_no_crc is True
    worker = serve_config(_args(role="reasoner"))
    assert worker.bus.mode == "client"
    assert worker.bus.connect == (bus.DEFAULT_ENDPOINT,)
    assert worker.bus.extra == {}  # a client: the router's limit applies


def test_serve_toml_per_role_tables_and_overrides(tmp_path) -> None:
    toml = tmp_path / "drarl.toml"
    toml.write_text(
        """
[serve]
data = "/srv/drarl"
max_upload_mb = 8
[zenoh]
connect = ["tcp/10.0.0.1:7447"]
[zenoh.reasoner]
connect = ["tcp/10.0.0.2:7447"]
[reasoner]
worker_memory_mb = 1500
worker_timeout_s = 60
[reasoner.reason]
samples = 500
"""
    )
    ingest = serve_config(_args(config=str(toml), role="ingest"))
    assert ingest.bus.connect == ("tcp/10.0.0.1:7447",)
    assert ingest.max_upload_bytes == 8 * 2**20
    assert str(ingest.data) == "/srv/drarl"
    reasoner = serve_config(_args(config=str(toml), role="reasoner", data="/tmp/x"))
    assert reasoner.bus.connect == ("tcp/10.0.0.2:7447",)
    assert reasoner.reason == {"samples": 500}
    assert (reasoner.worker.memory_mb, reasoner.worker.timeout_s) == (1500, 60)
    assert str(reasoner.data) == "/tmp/x"  # the command line wins
    toml.write_text("[serve]\nthreads = 4\n")
    with pytest.raises(ConfigError, match="unknown keys in \\[serve\\]"):
        serve_config(_args(config=str(toml)))


def test_serve_refuses_a_worker_timeout_at_or_over_the_lease() -> None:
    # else a slow case is claimed again before its verdict, and hits the claims cap
    from drarl_sumo.service.server import ServeConfig, serve
    from drarl_sumo.service.worker import WorkerLimits

    with pytest.raises(ConfigError, match="worker_timeout_s = 600 must be below lease_s = 600"):
        serve(ServeConfig(worker=WorkerLimits(timeout_s=600.0), lease_s=600.0))


def test_serve_trainer_settings_reach_the_serve_config(tmp_path) -> None:
    """[trainer] and [jobs] of the TOML and --trainer-dir (which wins) reach ServeConfig: the
    first version read neither --trainer-dir nor in_all (a review found it)."""
    toml = tmp_path / "drarl.toml"
    toml.write_text(
        """
[serve]
data = "/srv/drarl"
[trainer]
workdir = "/srv/trainer"
in_all = false
[jobs]
lease_s = 120
retrain_every = 3
[jobs.auto]
net = "intersection"
frames = 500
[jobs.gate]
mild_cases = 4
"""
    )
    cfg = serve_config(_args(config=str(toml)))
    assert cfg.trainer_in_all is False
    assert cfg.trainer_dir == Path("/srv/trainer")
    assert cfg.jobs["lease_s"] == 120
    assert cfg.jobs["retrain_every"] == 3
    assert cfg.jobs["gate"].mild_cases == 4
    given = serve_config(_args(config=str(toml), role="trainer", trainer_dir="/var/lib/t-1"))
    assert given.trainer_dir == Path("/var/lib/t-1")
    assert serve_config(_args()).trainer_in_all is True
    assert serve_config(_args(data="/d")).trainer_dir == Path("/d/trainer")
    toml.write_text("[jobs]\nretrain_every = 2\n[jobs.auto]\nframes = 0\n")
    with pytest.raises(ConfigError, match=r"\[jobs.auto\]"):
        serve_config(_args(config=str(toml)))
