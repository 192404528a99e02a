"""The fleet registry, the users file and the per-vehicle ACL entries (``service/fleet.py``,
``drarl fleet``). The same entries on a real router: ``tests/test_service_security.py``."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
import zenoh
from service_proc import REPO, endpoint, free_port

from drarl_sumo.cli import build_parser, main
from drarl_sumo.cli_service import serve_config
from drarl_sumo.errors import ConfigError
from drarl_sumo.service import bus, fleet

ZENOH_DIR = REPO / "services" / "zenoh"
#: The users file of the service and the analyst, before any vehicle (no comments: zenoh has none).
BASE_USERS = "drarl-service:svc-password\nanalyst:ana-password\n"


@pytest.fixture
def etc(tmp_path) -> Path:
    """A stand-in for /etc/drarl: a users file with the service and the analyst, no registry."""
    (tmp_path / "users.txt").write_text(BASE_USERS)
    return tmp_path


def _add(etc: Path, *ids: str, **kw) -> dict[str, str]:
    return fleet.add_vehicles(ids, registry=etc / "fleet.json", users_file=etc / "users.txt", **kw)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _files(etc: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in sorted(etc.iterdir())}


# ============================================================================ the registry


def test_registry_round_trip(tmp_path) -> None:
    path = tmp_path / "fleet.json"
    fleet.save_registry(path, ["vehicle-0002", "vehicle-0001"])
    assert json.loads(path.read_text()) == {"vehicles": ["vehicle-0001", "vehicle-0002"]}
    assert fleet.load_registry(path) == ["vehicle-0001", "vehicle-0002"]
    assert _mode(path) == 0o644  # not a secret: the router's user reads it
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left


def test_a_missing_registry_is_an_error_naming_it_unless_allowed(tmp_path) -> None:
    path = tmp_path / "fleet.json"
    with pytest.raises(ConfigError, match=f"fleet registry {path}: no such file.*drarl fleet add"):
        fleet.load_registry(path)
    assert fleet.load_registry(path, missing_ok=True) == []


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("not json", "not JSON"),
        ('["vehicle-0001"]', "must be"),
        ('{"vehicles": ["vehicle-0001"], "extra": 1}', "must be"),
        ('{"vehicles": ["ok", "../etc"]}', "'../etc'"),
        ('{"vehicles": ["v1", "v1"]}', "'v1' is given twice"),
    ],
)
def test_a_bad_registry_is_refused(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "fleet.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        fleet.load_registry(path)


# ============================================================================ add / remove


def test_add_writes_a_password_line_per_vehicle_and_the_registry(etc) -> None:
    passwords = _add(etc, "vehicle-0001", "vehicle-0002")
    assert list(passwords) == ["vehicle-0001", "vehicle-0002"]
    assert len(set(passwords.values())) == 2
    for password in passwords.values():
        assert len(password) >= 43  # token_urlsafe(32): 256 random bits
        assert ":" not in password
        assert password.strip() == password
    lines = (etc / "users.txt").read_text().splitlines()
    # the service's and the analyst's lines are kept as they were; one line per vehicle after them
    assert lines == [*BASE_USERS.splitlines(), *(f"{v}:{p}" for v, p in passwords.items())]
    assert _mode(etc / "users.txt") == 0o640
    assert fleet.load_registry(etc / "fleet.json") == ["vehicle-0001", "vehicle-0002"]
    assert fleet.users(etc / "users.txt") == ["drarl-service", "analyst", "vehicle-0001", "vehicle-0002"]
    assert sorted(p.name for p in etc.iterdir()) == ["fleet.json", "users.txt"]  # no temp files


def test_the_users_file_is_0640_whatever_the_umask_and_keeps_its_owner(etc, monkeypatch) -> None:
    """Written 0640 before a byte of it exists (umask 077 would make it 0600: the router's group
    could not read it), and given the existing file's owner (root:drarl in production)."""
    users = etc / "users.txt"
    users.chmod(0o600)
    owners: list[tuple[int, int]] = []
    real_fchown = os.fchown

    def fchown(fd: int, uid: int, gid: int) -> None:
        owners.append((uid, gid))
        real_fchown(fd, uid, gid)

    monkeypatch.setattr(os, "fchown", fchown)
    old = os.umask(0o077)
    try:
        _add(etc, "vehicle-0001")
    finally:
        os.umask(old)
    assert _mode(users) == 0o640
    st = users.stat()
    assert owners[0] == (st.st_uid, st.st_gid)


def test_a_duplicate_or_taken_id_is_refused_and_nothing_is_written(etc) -> None:
    _add(etc, "vehicle-0001")
    before = _files(etc)
    with pytest.raises(ConfigError, match="'vehicle-0001' is already in the fleet"):
        _add(etc, "vehicle-0003", "vehicle-0001")
    # a username of another subject (or a line left by hand) cannot become a vehicle
    with pytest.raises(ConfigError, match=r"'analyst'.*already has a user 'analyst'"):
        _add(etc, "analyst")
    with pytest.raises(ConfigError, match="'vehicle-0004' is given twice"):
        _add(etc, "vehicle-0004", "vehicle-0004")
    assert _files(etc) == before


@pytest.mark.parametrize("bad", ["../etc", "a/b", "*", "vehicle:1", "", "-leading", "x" * 129, "a b"])
def test_a_bad_id_is_refused_with_an_error_naming_it(etc, bad: str) -> None:
    before = _files(etc)
    with pytest.raises(ConfigError, match="bad id: vehicle_id") as err:
        _add(etc, "vehicle-0001", bad)
    assert repr(bad)[:30] in str(err.value)
    assert _files(etc) == before


def test_add_refuses_to_write_on_a_users_file_zenoh_would_refuse(etc) -> None:
    (etc / "users.txt").write_text(BASE_USERS + "# a comment\n")
    with pytest.raises(ConfigError, match=r"users.txt:3: not a user:password line"):
        _add(etc, "vehicle-0001")
    assert not (etc / "fleet.json").exists()


def test_credentials_dir_gets_one_0600_env_file_per_vehicle(etc, tmp_path) -> None:
    creds = tmp_path / "creds"
    creds.mkdir()
    passwords = _add(etc, "vehicle-0001", credentials_dir=creds)
    env = creds / "vehicle-0001.env"
    assert env.read_text() == (
        f"{bus.USER_ENV}=vehicle-0001\n{bus.PASSWORD_ENV}={passwords['vehicle-0001']}\n"
    )
    assert _mode(env) == 0o600
    (creds / "vehicle-0002.env").write_text("someone else's\n")
    with pytest.raises(ConfigError, match=r"vehicle-0002\.env exists"):
        _add(etc, "vehicle-0002", credentials_dir=creds)
    assert fleet.load_registry(etc / "fleet.json") == ["vehicle-0001"]


def test_remove_drops_the_registry_entry_and_the_users_line(etc) -> None:
    passwords = _add(etc, "vehicle-0001", "vehicle-0002")
    fleet.remove_vehicles(["vehicle-0001"], registry=etc / "fleet.json", users_file=etc / "users.txt")
    assert fleet.load_registry(etc / "fleet.json") == ["vehicle-0002"]
    assert (etc / "users.txt").read_text() == BASE_USERS + f"vehicle-0002:{passwords['vehicle-0002']}\n"
    assert _mode(etc / "users.txt") == 0o640
    with pytest.raises(ConfigError, match="'vehicle-0001' is not in the fleet"):
        fleet.remove_vehicles(["vehicle-0001"], registry=etc / "fleet.json", users_file=etc / "users.txt")


# ============================================================================ the ACL


def test_acl_entries_of_one_vehicle() -> None:
    subjects, rules, policies = fleet.acl_entries(["vehicle-0001"])
    keys = ["drarl/ingest/vehicle-0001/*"]
    assert subjects == [{"id": "vehicle:vehicle-0001", "usernames": ["vehicle-0001"]}]
    assert rules == [
        {
            "id": "vehicle:vehicle-0001:upload-query",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": keys,
        },
        {
            "id": "vehicle:vehicle-0001:upload-reply",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["reply"],
            "key_exprs": keys,
        },
        {
            "id": "vehicle:vehicle-0001:policy-query",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": ["drarl/policies/current/**"],
        },
        {
            "id": "vehicle:vehicle-0001:policy-reply",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["reply"],
            "key_exprs": ["drarl/policies/current/**"],
        },
    ]
    assert policies == [
        {
            "id": "vehicle:vehicle-0001",
            "subjects": ["vehicle:vehicle-0001"],
            "rules": [
                f"vehicle:vehicle-0001:{r}"
                for r in ("upload-query", "upload-reply", "policy-query", "policy-reply")
            ],
        }
    ]
    # a vehicle may fetch the current policy of any net, and no other policy key
    fetch = zenoh.KeyExpr("drarl/policies/current/**")
    assert fetch.includes(zenoh.KeyExpr(bus.current_policy_key("intersection")))
    assert not fetch.includes(zenoh.KeyExpr(bus.policy_key("intersection-v2")))
    # the upload key of that vehicle is one of the rule's keys, another vehicle's is not
    rule = zenoh.KeyExpr(keys[0])
    assert rule.includes(zenoh.KeyExpr(bus.ingest_key("vehicle-0001", "case-1")))
    assert not rule.includes(zenoh.KeyExpr(bus.ingest_key("vehicle-0002", "case-1")))


def _acl(conf) -> dict:
    return json.loads(conf.get_json("access_control"))


def test_apply_fleet_on_the_committed_router_config_is_accepted_by_zenoh(tmp_path) -> None:
    """zenoh parses the merged config, and a router really opens with it (zenoh checks the ACL,
    e.g. unique ids and that each policy's subjects exist, only when a session opens)."""
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "router.json5"))
    committed = _acl(conf)
    fleet.apply_fleet(conf, ["vehicle-0001", "vehicle-0002"])
    merged = _acl(zenoh.Config.from_json5(str(conf)))
    for name in ("subjects", "rules", "policies"):
        assert merged[name][: len(committed[name])] == committed[name]  # the committed ones, first
    added = {s["id"] for s in merged["subjects"][len(committed["subjects"]) :]}
    assert added == {"vehicle:vehicle-0001", "vehicle:vehicle-0002"}
    # no committed rule but the service's own opens drarl/ingest/** (the old shared fleet rule)
    for rule in committed["rules"]:
        if rule["id"] != "service-everything":
            assert not any(k.startswith("drarl/ingest") for k in rule["key_exprs"]), rule
    users = tmp_path / "users.txt"
    users.write_text(BASE_USERS)
    conf.insert_json5("listen/endpoints", json.dumps([endpoint(free_port())]))  # no TLS here
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    zenoh.open(conf).close()


def test_apply_fleet_refuses_a_vehicle_named_like_another_subjects_user() -> None:
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "router.json5"))
    with pytest.raises(ConfigError, match="'analyst' is already a username of subject 'analyst'"):
        fleet.apply_fleet(conf, ["vehicle-0001", "analyst"])
    fleet.apply_fleet(conf, ["vehicle-0001"])
    with pytest.raises(ConfigError, match="vehicle-0001"):
        fleet.apply_fleet(conf, ["vehicle-0001"])  # merged twice


def test_render_merges_the_registry_and_adds_no_credentials(etc, monkeypatch) -> None:
    _add(etc, "vehicle-0001")
    monkeypatch.setenv(bus.USER_ENV, "drarl-service")
    monkeypatch.setenv(bus.PASSWORD_ENV, "the-service-password")
    text = fleet.render(ZENOH_DIR / "router.json5", etc / "fleet.json")
    assert text.startswith("// Made by `drarl fleet render`")
    assert "the-service-password" not in text
    conf = zenoh.Config.from_json5(text)
    assert "vehicle:vehicle-0001" in {s["id"] for s in _acl(conf)["subjects"]}
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == "/etc/drarl/users.txt"
    open_acl = etc / "open.json5"
    open_acl.write_text('{ mode: "router", access_control: { enabled: false } }')
    with pytest.raises(ConfigError, match="access_control is off"):
        fleet.render(open_acl, etc / "fleet.json")
    with pytest.raises(ConfigError, match="no such file"):
        fleet.render(ZENOH_DIR / "router.json5", etc / "missing.json")


# ============================================================================ drarl serve


def test_bus_config_merges_the_fleet_only_into_an_enabled_acl(etc) -> None:
    _add(etc, "vehicle-0001")
    router = bus.BusConfig(config_file=ZENOH_DIR / "router.json5", fleet=etc / "fleet.json")
    subjects = {s["id"] for s in _acl(router.zenoh_config())["subjects"]}
    assert subjects == {"service", "analyst", "operator", "trainer", "vehicle:vehicle-0001"}
    missing = bus.BusConfig(config_file=ZENOH_DIR / "router.json5", fleet=etc / "missing.json")
    with pytest.raises(ConfigError, match=f"fleet registry {etc / 'missing.json'}: no such file"):
        missing.zenoh_config()
    # no access control (the embedded default, a client's file): nothing to merge, nothing read
    for config_file in (None, ZENOH_DIR / "ingest.json5"):
        conf = bus.BusConfig(
            config_file=config_file, mode="router", fleet=etc / "missing.json"
        ).zenoh_config()
        assert _acl(conf)["enabled"] is False


def _serve_args(*argv: str):
    return build_parser().parse_args(["serve", "--config", str(REPO / "services" / "drarl.toml"), *argv])


@pytest.mark.parametrize(
    ("role", "merged"), [("all", True), ("router", True), ("ingest", False), ("reasoner", False)]
)
def test_only_the_router_roles_take_the_toml_fleet(role: str, merged: bool) -> None:
    cfg = serve_config(_serve_args("--role", role))
    assert cfg.bus.fleet == (Path("/etc/drarl/fleet.json") if merged else None)


def test_serve_fleet_option_overrides_the_toml(tmp_path) -> None:
    cfg = serve_config(_serve_args("--role", "router", "--fleet", str(tmp_path / "f.json")))
    assert cfg.bus.fleet == tmp_path / "f.json"


# ============================================================================ drarl fleet


def _drarl(etc: Path, *argv: str) -> list[str]:
    return [*argv, "--registry", str(etc / "fleet.json")]


def test_the_fleet_commands(etc, capsys) -> None:
    users = ["--users", str(etc / "users.txt")]
    assert main(_drarl(etc, "fleet", "add", "vehicle-0001", "vehicle-0002", *users)) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert [line.split()[0] for line in lines] == [
        "DRARL_ZENOH_USER=vehicle-0001",
        "DRARL_ZENOH_USER=vehicle-0002",
    ]
    password = lines[0].split()[1].removeprefix("DRARL_ZENOH_PASSWORD=")
    assert f"vehicle-0001:{password}\n" in (etc / "users.txt").read_text()
    assert "shown only here" in err
    assert "restart the router" in err

    assert main(_drarl(etc, "fleet", "list")) == 0
    assert capsys.readouterr().out == "vehicle-0001\nvehicle-0002\n"
    assert main(_drarl(etc, "fleet", "remove", "vehicle-0001", *users)) == 0
    assert capsys.readouterr().out == "vehicle-0001: removed\n"
    assert main(_drarl(etc, "fleet", "list", "--json")) == 0
    assert json.loads(capsys.readouterr().out) == {"vehicles": ["vehicle-0002"]}

    out_file = etc / "router.json5"
    template = ["--zenoh-config", str(ZENOH_DIR / "router.json5"), "-o", str(out_file)]
    assert main(_drarl(etc, "fleet", "render", *template)) == 0
    capsys.readouterr()
    assert "vehicle:vehicle-0002" in {
        s["id"] for s in _acl(zenoh.Config.from_file(str(out_file)))["subjects"]
    }
    assert _mode(out_file) == 0o644


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["fleet", "add", "../x"], "bad id: vehicle_id = '../x'"),
        (["fleet", "remove", "vehicle-0009"], "no such file"),
        (["fleet", "list"], "no such file"),
    ],
)
def test_fleet_bad_input_exits_2_with_one_line(etc, capsys, argv: list[str], match: str) -> None:
    users = [] if argv[1] == "list" else ["--users", str(etc / "users.txt")]
    assert main([*_drarl(etc, *argv), *users]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1
    assert err.startswith("drarl: error: ")
    assert match in err
