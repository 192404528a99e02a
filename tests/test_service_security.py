"""The service's zenoh security with real processes: who may connect, and who may do what.

One `drarl serve --role all` subprocess (router + ingest + reasoner) runs for the whole module on
a free loopback port, with multicast scouting off and a fresh data folder. Its router config is
the committed ``services/zenoh/all.json5`` with only these test overrides:

* ``listen/endpoints``: the free TCP port (no TLS listener: the test has no certificates);
* ``transport/auth/usrpwd/dictionary_file``: a tmp users file;
* ``access_control/subjects``: each committed subject's ``usernames`` rewritten, by subject id,
  to one test user (``service`` -> svc, ``analyst`` -> ana). The rules and policies, which are
  what this module tests, are the committed ones, unchanged.

The vehicles are made the production way: ``drarl fleet add`` writes their lines of the users
file (random passwords) and the fleet registry, ``drarl fleet remove`` revokes one, and ``drarl
serve --fleet REGISTRY`` merges the registry's per-vehicle ACL entries into the router at start.

The clients use the committed ``fleet.json5`` / ``analyst.json5`` / ``ingest.json5`` with
``--connect`` overriding their endpoint, and take their credentials from DRARL_ZENOH_USER /
DRARL_ZENOH_PASSWORD (or from ``BusConfig(user=, password=)`` in this process), as in production.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import time
from collections.abc import Iterator
from contextlib import closing
from functools import cache
from pathlib import Path

import pytest
import zenoh
from service_proc import DRARL, REPO, Serve, endpoint, free_port, sample_case

from drarl_sumo.errors import ConfigError
from drarl_sumo.mcap_io import case_to_bytes
from drarl_sumo.service import bus, client

ZENOH_DIR = REPO / "services" / "zenoh"
CLIENT_CONFIGS = ("ingest", "reasoner", "trainer", "fleet", "analyst")
CASE_FILE = next((REPO / "scenarios" / "samples" / "pedestrian_rush" / "cases").glob("*.mcap"))
#: The two test vehicles of the registry, and one added then removed (``drarl fleet remove``).
CAR_A, CAR_B, CAR_GONE = "test-car-a", "test-car-b", "test-car-gone"
#: In the users file but not in the registry (a line added by hand): no ACL entry at all.
STRAY = ("stray-car", "stray-test-password-4")


@dataclasses.dataclass(frozen=True)
class Cred:
    """A test user: its zenoh credential and the committed client config it uses."""

    user: str
    password: str
    config: str


#: The test user of each committed ACL subject (subject id -> credential).
USERS = {
    "service": Cred("svc", "svc-test-password-1", "ingest"),
    "analyst": Cred("ana", "ana-test-password-3", "analyst"),
    "operator": Cred("ops", "ops-test-password-5", "analyst"),
    "trainer": Cred("trn", "trn-test-password-6", "trainer"),
}
#: What a forging vehicle session answers on drarl/reasons/**.
FAKE_REASON = {"case_id": "forged", "verdict": "casual", "objects": [], "forged_by": "fleet"}


def _insert(conf, path: str, value) -> None:
    conf.insert_json5(path, json.dumps(value))


def _router_config(
    dst: Path, port: int, users_file: Path, *, source: str = "all.json5", acl: bool = True
) -> Path:
    """``source`` (a committed router config) with the test overrides of the module docstring,
    written to ``dst``."""
    conf = zenoh.Config.from_file(str(ZENOH_DIR / source))
    _insert(conf, "listen/endpoints", [endpoint(port)])
    _insert(conf, "transport/auth/usrpwd/dictionary_file", str(users_file))
    subjects = json.loads(conf.get_json("access_control/subjects"))
    # the committed file must name exactly these subjects (the vehicles come from the registry),
    # or the rewrite would leave one out
    assert sorted(s["id"] for s in subjects) == sorted(USERS)
    for subject in subjects:
        subject["usernames"] = [USERS[subject["id"]].user]
    _insert(conf, "access_control/subjects", subjects)
    if not acl:
        _insert(conf, "access_control/enabled", False)
    dst.write_text(str(conf))  # str(Config) is the whole config as JSON (JSON5 reads it back)
    return dst


def _open(cred: Cred, port: int, password: str | None = None):
    """A client session of ``cred``'s user, from its committed client config."""
    return bus.BusConfig(
        config_file=ZENOH_DIR / f"{cred.config}.json5",
        connect=(endpoint(port),),
        user=cred.user,
        password=cred.password if password is None else password,
    ).open()


def _cli(args: list[str], cred: Cred, port: int, password: str | None = None):
    """``drarl ARGS`` as ``cred``'s user (credentials in the environment, as in production)."""
    env = {
        **os.environ,
        bus.USER_ENV: cred.user,
        bus.PASSWORD_ENV: cred.password if password is None else password,
    }
    config = ["--zenoh-config", str(ZENOH_DIR / f"{cred.config}.json5")]
    return subprocess.run(
        [*DRARL, *args, *config, "--connect", endpoint(port)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _drarl(*args: str) -> subprocess.CompletedProcess:
    run = subprocess.run([*DRARL, *args], cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert run.returncode == 0, run.stdout + run.stderr
    return run


def _replies(session, selector: str, **kwargs) -> list[tuple[str, str]]:
    """Every reply, unconsolidated (a forged reply must not hide behind the real one):
    ``("ok" | "err", payload text)``."""
    out = []
    for reply in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=3.0, **kwargs):
        if reply.ok is not None:
            out.append(("ok", reply.ok.payload.to_string()))
        else:
            out.append(("err", reply.err.payload.to_string()))
    return out


def _forging_queryable(session):
    """A queryable on drarl/reasons/** that answers every query with :data:`FAKE_REASON`."""

    def answer(query) -> None:
        with query:  # finalise it: the asker's reply stream ends at once
            query.reply(query.key_expr, json.dumps(FAKE_REASON).encode())

    return session.declare_queryable(f"{bus.PREFIX}/reasons/**", answer)


def _is_forged(payload: str) -> bool:
    return "forged_by" in payload


def _wait_until(predicate, timeout: float, poll_s: float = 0.2) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


@cache
def _case_bytes(case_id: str, vehicle_id: str) -> bytes:
    """A valid case (the sample, under these ids) as MCAP bytes."""
    return case_to_bytes(dataclasses.replace(sample_case(), case_id=case_id, vehicle_id=vehicle_id))


def _cases_of(session, vehicle_id: str) -> set[str]:
    """The case ids the service holds for ``vehicle_id`` (any state), asked with ``session``."""
    return {answer["case_id"] for answer in client.reasons(session, vehicle=vehicle_id, state="all")}


# =============================================================================== fixtures


@dataclasses.dataclass(frozen=True)
class Fleet:
    """The module's secrets: the users file, the fleet registry, every test credential."""

    users: Path
    registry: Path
    creds: dict[str, Cred]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Fleet:
    """The users file and the registry, made with ``drarl fleet add`` / ``remove``."""
    tmp = tmp_path_factory.mktemp("fleet")
    users, registry = tmp / "users.txt", tmp / "fleet.json"
    # no comments: zenoh's dictionary has none (a `#` line without `:` stops the router)
    users.write_text("".join(f"{c.user}:{c.password}\n" for c in USERS.values()) + ":".join(STRAY) + "\n")
    files = ["--registry", str(registry), "--users", str(users)]
    added = _drarl("fleet", "add", CAR_A, CAR_B, CAR_GONE, *files)
    creds = dict(USERS)
    for line in added.stdout.splitlines():  # DRARL_ZENOH_USER=... DRARL_ZENOH_PASSWORD=...
        user, password = (part.split("=", 1)[1] for part in line.split())
        creds[user] = Cred(user, password, "fleet")
    assert sorted(creds) == sorted([*USERS, CAR_A, CAR_B, CAR_GONE]), added.stdout
    _drarl("fleet", "remove", CAR_GONE, *files)
    creds[STRAY[0]] = Cred(*STRAY, "fleet")
    return Fleet(users, registry, creds)


@pytest.fixture(scope="module")
def service(tmp_path_factory, fleet) -> Iterator[int]:
    """The secured service (role all); yields its port. Stopped with SIGTERM: it must exit 0."""
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    config = _router_config(tmp / "router.json5", port, fleet.users)
    svc = USERS["service"]
    proc = Serve(
        [
            # the production TOML (its data folder, zenoh file and fleet are overridden below)
            "--config",
            "services/drarl.toml",
            "--role",
            "all",
            "--zenoh-config",
            str(config),
            "--fleet",
            str(fleet.registry),
            "--data",
            str(tmp / "data"),
            "--listen",
            endpoint(port),
        ],
        tmp / "serve.log",
        env={bus.USER_ENV: svc.user, bus.PASSWORD_ENV: svc.password},
    )
    try:
        proc.wait_ready(timeout=60.0)
        # up = the analyst's `drarl query status` answers through the ACL
        answered = _wait_until(
            lambda: _cli(["query", "status", "--json"], USERS["analyst"], port).returncode == 0,
            timeout=20.0,
            poll_s=0.5,
        )
        assert answered, proc.text()
    except BaseException:
        proc.kill()
        raise
    yield port
    try:
        rc = proc.stop(timeout=20.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"drarl serve did not stop within 20 s of SIGTERM:\n{proc.text()}")
    assert rc == 0, proc.text()


@pytest.fixture(scope="module")
def analyst(service):
    """An analyst session for the module."""
    with closing(_open(USERS["analyst"], service)) as session:
        yield session


@pytest.fixture(scope="module")
def operator(service):
    """A session with the service's own credential: it sees every case of every vehicle."""
    with closing(_open(USERS["service"], service)) as session:
        yield session


@pytest.fixture(scope="module")
def analyst_events(analyst) -> list[str]:
    """Keys of every drarl/events/** sample the analyst receives (subscribed before the upload)."""
    keys: list[str] = []
    sub = analyst.declare_subscriber(
        f"{bus.PREFIX}/events/**", lambda sample: keys.append(str(sample.key_expr))
    )
    time.sleep(0.3)  # let the router learn the subscription before anything is put
    yield keys
    sub.undeclare()


@pytest.fixture(scope="module")
def case_file_a(tmp_path_factory) -> Path:
    """The sample case as vehicle A's (a vehicle can upload only its own cases)."""
    path = tmp_path_factory.mktemp("cases") / CASE_FILE.name
    path.write_bytes(_case_bytes(CASE_FILE.stem, CAR_A))
    return path


@pytest.fixture(scope="module")
def uploaded(service, fleet, analyst_events, case_file_a) -> tuple[subprocess.CompletedProcess, str]:
    """``drarl upload`` of vehicle A's case with A's credential; (the run, the case id)."""
    run = _cli(["upload", str(case_file_a), "--json"], fleet.creds[CAR_A], service)
    return run, CASE_FILE.stem


# ========================================================================= static checks


def test_router_and_all_configs_share_the_security() -> None:
    """The single-process config and the production router enforce the same rules."""
    router = zenoh.Config.from_file(str(ZENOH_DIR / "router.json5"))
    single = zenoh.Config.from_file(str(ZENOH_DIR / "all.json5"))
    for path in ("mode", "access_control", "transport/auth", "transport/link/tls", "scouting", "listen"):
        assert json.loads(router.get_json(path)) == json.loads(single.get_json(path)), path
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    # zenoh reads a subject without usernames (or interfaces...) as EVERY client
    assert all(subject["usernames"] for subject in acl["subjects"])


@pytest.mark.parametrize("name", CLIENT_CONFIGS)
def test_client_configs_hold_no_credentials(name: str) -> None:
    """Credentials come from the environment; a committed client file never holds one."""
    conf = zenoh.Config.from_file(str(ZENOH_DIR / f"{name}.json5"))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("transport/auth/usrpwd")) == {
        "user": None,
        "password": None,
        "dictionary_file": None,
    }
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


# ============================================================================ authentication


@pytest.mark.parametrize(
    ("user", "password"), [(CAR_A, "not-the-password"), ("nobody", "whatever"), (CAR_A, "")]
)
def test_a_bad_credential_cannot_open_a_session(service, user: str, password: str) -> None:
    """A wrong password or an unknown user is refused when the session opens."""
    with pytest.raises(ConfigError, match="cannot open a session"):
        bus.BusConfig(mode="client", connect=(endpoint(service),), user=user, password=password).open()


def test_upload_with_a_wrong_password_exits_2_with_a_clear_error(service, fleet, case_file_a) -> None:
    run = _cli(["upload", str(case_file_a)], fleet.creds[CAR_A], service, password="not-the-password")
    assert run.returncode == 2, run.stdout + run.stderr
    assert "cannot open a session" in run.stderr
    assert endpoint(service) in run.stderr


def test_a_vehicle_removed_from_the_fleet_cannot_connect(service, fleet) -> None:
    """``drarl fleet remove`` took its line out of the users file: its password, which worked
    before, is refused at connect."""
    with pytest.raises(ConfigError, match="cannot open a session"):
        _open(fleet.creds[CAR_GONE], service)


def test_a_user_outside_the_registry_can_connect_but_not_upload(service, operator, fleet) -> None:
    """A users-file line added by hand, without ``drarl fleet add``: no ACL entry, so even an
    upload under its own name is dropped (default deny)."""
    case_id = "stray-upload"
    with closing(_open(fleet.creds[STRAY[0]], service)) as stray:
        replies = _replies(stray, bus.ingest_key(STRAY[0], case_id), payload=_case_bytes(case_id, STRAY[0]))
    assert replies == []
    assert _cases_of(operator, STRAY[0]) == set()


# ============================================================================ authorisation


def test_a_vehicle_uploads_a_case_and_it_is_stored(uploaded) -> None:
    run, case_id = uploaded
    assert run.returncode == 0, run.stdout + run.stderr
    answer = json.loads(run.stdout.splitlines()[0])
    assert answer["status"] == "stored"
    assert answer["case_id"] == case_id


def test_each_vehicle_uploads_its_own_cases(service, operator, fleet) -> None:
    """Both registered vehicles' own uploads go through, stored under their own ids."""
    for car in (CAR_A, CAR_B):
        case_id = f"own-{car}"
        with closing(_open(fleet.creds[car], service)) as session:
            result = client.upload_bytes(session, _case_bytes(case_id, car), case_id, car)
        assert result.status == "stored", result.detail
        assert case_id in _cases_of(operator, car)


@pytest.mark.parametrize(
    "selector",
    [
        bus.ingest_key(CAR_B, "impersonated"),  # B's upload key
        f"{bus.PREFIX}/ingest/*/impersonated",  # any vehicle's: it includes B's
        f"{bus.PREFIX}/ingest/{CAR_B}/*",
        f"{bus.PREFIX}/ingest/**",
    ],
)
def test_a_vehicle_cannot_upload_as_another(service, operator, fleet, selector: str) -> None:
    """Vehicle A's credential sends a valid case of vehicle B on B's keys: the router drops the
    query (no reply at all, not even an error), and the service stores nothing for B."""
    data = _case_bytes("impersonated", CAR_B)
    with closing(_open(fleet.creds[CAR_A], service)) as car_a:
        replies = _replies(car_a, selector, payload=data)
        result = client.upload_bytes(car_a, data, "impersonated", CAR_B, timeout=5.0)
    assert replies == []
    assert result.status == "error"
    assert "no ingest service answered" in result.detail
    assert "impersonated" not in _cases_of(operator, CAR_B)
    with pytest.raises(client.ServiceError, match="unknown case"):
        client.reason(operator, "impersonated")


def test_a_case_id_cannot_be_squatted(service, operator, fleet) -> None:
    """A vehicle that uploads a case id first does not take it from another: B's own case with
    the same id is stored too, as B's (the store keys a case by vehicle and id)."""
    case_id = "squatted-id"
    with closing(_open(fleet.creds[CAR_A], service)) as car_a:
        first = client.upload_bytes(car_a, _case_bytes(case_id, CAR_A), case_id, CAR_A)
    with closing(_open(fleet.creds[CAR_B], service)) as car_b:
        second = client.upload_bytes(car_b, _case_bytes(case_id, CAR_B), case_id, CAR_B)
    assert first.status == "stored", first.detail
    assert second.status == "stored", second.detail
    assert case_id in _cases_of(operator, CAR_A)
    assert case_id in _cases_of(operator, CAR_B)
    for car in (CAR_A, CAR_B):
        assert client.reason(operator, case_id, car)["case_id"] == case_id


def test_the_analyst_hears_the_service_events(uploaded, analyst_events) -> None:
    """The analyst's subscription works: the service's drarl/events/cases/... reaches it."""
    _run, case_id = uploaded
    key = bus.case_event_key(CAR_A, case_id)
    assert _wait_until(lambda: key in analyst_events, timeout=5.0), analyst_events


def test_a_vehicle_cannot_answer_reasons(service, fleet, analyst, uploaded) -> None:
    """A vehicle session's queryable on drarl/reasons/** never reaches an analyst: the router
    drops its declaration (and would drop its replies), so only the service answers."""
    _run, case_id = uploaded
    with closing(_open(fleet.creds[CAR_A], service)) as car:
        forger = _forging_queryable(car)
        time.sleep(0.5)  # time for the declaration to reach the router, were it allowed
        # the forger works: its own session hears it (a local answer, never sent to the router)
        assert any(
            _is_forged(p)
            for kind, p in _replies(
                car, bus.reason_key(CAR_A, "any"), allowed_destination=zenoh.Locality.SESSION_LOCAL
            )
            if kind == "ok"
        )
        unknown = _replies(analyst, bus.reason_key(CAR_A, "no-such-case"))
        known = _replies(analyst, bus.reason_key(CAR_A, case_id))
        listing = _replies(analyst, f"{bus.REASONS_ALL}?state=all")
        forger.undeclare()
    assert not any(_is_forged(payload) for _kind, payload in unknown + known + listing)
    assert len(unknown) == 1
    assert unknown[0][0] == "err"
    assert json.loads(unknown[0][1])["error"] == "unknown case"
    assert [kind for kind, _p in known] == ["ok"]
    assert json.loads(known[0][1])["case_id"] == case_id
    assert case_id in {json.loads(p)["case_id"] for kind, p in listing if kind == "ok"}


@pytest.mark.parametrize(
    "selector",
    [
        f"{bus.PREFIX}/reasons/**",
        bus.REASONS_ALL,
        bus.reason_key(CAR_A, CASE_FILE.stem),
        bus.STATUS,
        f"{bus.WORK_CLAIM}?worker=car1",
        f"{bus.JOB_CLAIM}?worker=car1",
        bus.JOBS_ALL,
        f"{bus.PREFIX}/policies/*",
        bus.policy_key("intersection-v1"),
    ],
)
def test_a_vehicle_cannot_read_reasons_status_or_work(service, fleet, uploaded, selector: str) -> None:
    """Outside its own drarl/ingest/{id}/* a vehicle's query is dropped: no answer at all."""
    with closing(_open(fleet.creds[CAR_A], service)) as car:
        assert [kind for kind, _p in _replies(car, selector) if kind == "ok"] == []


def test_a_vehicle_cannot_forge_events_or_liveliness(service, fleet, analyst, analyst_events) -> None:
    """A vehicle session's event puts never reach subscribers, and its liveliness token (a fake
    reasoner) never reaches the service."""
    forged_event = bus.reason_event_key(CAR_A, "forged-event")
    with closing(_open(fleet.creds[CAR_A], service)) as car:
        token = car.liveliness().declare_token(bus.alive_key("reasoner", "forged-worker"))
        car.put(forged_event, json.dumps(FAKE_REASON).encode())
        time.sleep(1.0)
        roles = client.status(analyst)["roles"]
        token.undeclare()
    assert forged_event not in analyst_events
    assert not any("forged-worker" in role for role in roles)
    assert any(role.startswith("reasoner/") for role in roles)


def test_analyst_cannot_upload_or_claim_work(service, analyst) -> None:
    data = CASE_FILE.read_bytes()
    upload = _replies(analyst, bus.ingest_key("av-analyst", "analyst-upload"), payload=data)
    claim = _replies(analyst, f"{bus.WORK_CLAIM}?worker=ana")
    assert [kind for kind, _p in upload + claim if kind == "ok"] == []


def test_only_an_operator_may_retry_a_case(service, analyst, uploaded) -> None:
    """``drarl case retry``: an analyst's query gets no answer at all; an operator's reaches the
    service (which then says why this case cannot be retried: it is not failed)."""
    _run, case_id = uploaded
    denied = _cli(["case", "retry", case_id, "--vehicle", CAR_A], USERS["analyst"], service)
    assert denied.returncode == 2
    assert "no service answered the retry" in denied.stderr
    allowed = _cli(["case", "retry", case_id, "--vehicle", CAR_A], USERS["operator"], service)
    assert allowed.returncode == 2
    assert f"not failed: {CAR_A}/{case_id} is " in allowed.stderr


def test_analyst_reads_the_reason_of_the_uploaded_case(analyst, analyst_events, uploaded) -> None:
    """The whole path through the ACL: vehicle upload -> ingest -> reasoner -> analyst query."""
    _run, case_id = uploaded
    answers: list[dict] = []

    def reasoned() -> bool:
        answers.append(client.reason(analyst, case_id, CAR_A))
        return "verdict" in answers[-1]

    assert _wait_until(reasoned, timeout=60.0, poll_s=0.5), answers[-1]
    assert answers[-1]["case_id"] == case_id
    assert answers[-1]["verdict"] in ("policy_failure", "casual")
    key = bus.reason_event_key(CAR_A, case_id)
    assert _wait_until(lambda: key in analyst_events, timeout=5.0), analyst_events


# ======================================================================= jobs and policies


def _ok(replies: list[tuple[str, str]]) -> list[str]:
    return [payload for kind, payload in replies if kind == "ok"]


def test_a_vehicle_fetches_its_nets_current_policy_and_nothing_else_new(service, fleet, tmp_path) -> None:
    """``drarl policy fetch`` with a vehicle's credential: the current policy's archive comes
    back; a submit, a publish or another vehicle's work gets no answer."""
    with closing(_open(fleet.creds[CAR_A], service)) as car:
        got = list(car.get(bus.current_policy_key("intersection"), timeout=10.0))
        assert len(got) == 1
        assert got[0].ok is not None
        assert json.loads(got[0].ok.attachment.to_bytes())["version"] == "intersection-v1"
        submit = _replies(car, bus.JOBS_SUBMIT, payload=b'{"net": "intersection"}')
        publish = _replies(car, bus.publish_key("intersection-v1") + "?force")
    assert submit == []
    assert publish == []
    fetched = _cli(
        ["policy", "fetch", "--net", "two_lane_road", "--out", str(tmp_path / "p"), "--json"],
        fleet.creds[CAR_B],
        service,
    )
    assert fetched.returncode == 0, fetched.stderr
    assert json.loads(fetched.stdout)["version"] == "two_lane_road-v1"
    assert (tmp_path / "p" / "policy.pt").is_file()


def test_an_analyst_reads_jobs_and_policies_but_cannot_submit_or_publish(service, analyst) -> None:
    versions = [json.loads(p)["version"] for p in _ok(_replies(analyst, f"{bus.PREFIX}/policies/*"))]
    assert {"intersection-v1", "two_lane_road-v1"} <= set(versions)
    assert [k for k, _p in _replies(analyst, bus.JOBS_ALL) if k == "err"] == []
    unknown = _replies(analyst, bus.job_key("job-20000101-000000-abcdef"))  # the query and its answer pass
    assert len(unknown) == 1
    assert unknown[0][0] == "err"
    assert "unknown job" in unknown[0][1]
    assert _replies(analyst, bus.JOBS_SUBMIT, payload=b'{"net": "two_lane_road"}') == []
    assert _replies(analyst, bus.publish_key("intersection-v1")) == []
    denied = _cli(["job", "submit", "--net", "two_lane_road"], USERS["analyst"], service)
    assert denied.returncode == 2
    assert "no service answered" in denied.stderr


def test_an_operator_submits_jobs_and_publishes(service) -> None:
    """An operator's submit reaches the service (here refused there: no case of that net is
    stored), and so does a publish."""
    submit = _cli(["job", "submit", "--net", "two_lane_road"], USERS["operator"], service)
    assert submit.returncode == 2
    assert "no reasoned case of net 'two_lane_road'" in submit.stderr
    note = "checked by hand; force=1"  # a note is text: it must not become the force parameter
    publish = _cli(
        ["job", "publish", "intersection-v1", "--note", note, "--json"], USERS["operator"], service
    )
    assert publish.returncode == 0, publish.stderr
    answer = json.loads(publish.stdout)
    assert answer["state"] == "published"
    assert answer["note"] == note
    assert answer["forced"] is False


def test_a_vehicle_or_analyst_cannot_be_a_trainer(service, fleet, analyst) -> None:
    """A trainer's liveliness token or job claim from a non-service credential never arrives."""
    with closing(_open(fleet.creds[CAR_A], service)) as car:
        token = car.liveliness().declare_token(bus.alive_key("trainer", "forged-trainer"))
        time.sleep(1.0)
        roles = client.status(analyst)["roles"]
        token.undeclare()
    assert not any("forged-trainer" in role for role in roles)
    assert any(role.startswith("trainer/") for role in roles)
    assert _ok(_replies(analyst, f"{bus.JOB_CLAIM}?worker=ana")) == []


def test_a_trainer_credential_works_the_job_queue_and_nothing_else(service, analyst) -> None:
    """The `trainer` subject: it may claim (the store answers: no job queued), hold a trainer
    token; it may not publish, submit, read reasons, or answer policy queries with its own."""
    with closing(_open(USERS["trainer"], service)) as trainer:
        claim = list(trainer.get(f"{bus.JOB_CLAIM}?worker=trn-1", timeout=10.0))
        assert len(claim) == 1
        assert json.loads(claim[0].ok.attachment.to_bytes()) == {"job_id": None}
        token = trainer.liveliness().declare_token(bus.alive_key("trainer", "trn-1"))
        forged = trainer.declare_queryable(
            f"{bus.PREFIX}/policies/**",
            lambda q: (q.reply(q.key_expr, b'{"forged_by": "trainer"}'), q.drop()),
        )
        time.sleep(1.0)
        roles = client.status(analyst)["roles"]
        listed = _replies(analyst, f"{bus.PREFIX}/policies/*")
        denied = {
            "publish": _replies(trainer, bus.publish_key("intersection-v1") + "?force=1"),
            "submit": _replies(trainer, bus.JOBS_SUBMIT, payload=b'{"net": "intersection"}'),
            "reasons": _replies(trainer, bus.REASONS_ALL),
            "status": _replies(trainer, bus.STATUS),
        }
        forged.undeclare()
        token.undeclare()
    assert any(role == "trainer/trn-1" for role in roles)
    assert listed
    assert not any(_is_forged(p) for _k, p in listed)
    assert denied == {"publish": [], "submit": [], "reasons": [], "status": []}


# ================================================================================== control


def test_control_without_the_acl_a_vehicle_session_could_forge_reasons(tmp_path, fleet) -> None:
    """The same router with access control off: the forger IS heard. So the ACL, not the
    routing or the test, is what keeps it out in :func:`test_a_vehicle_cannot_answer_reasons`."""
    port = free_port()
    config = _router_config(tmp_path / "open.json5", port, fleet.users, acl=False)
    with (
        closing(bus.BusConfig(config_file=config).open()),
        closing(_open(fleet.creds[CAR_A], port)) as car,
        closing(_open(USERS["analyst"], port)) as analyst,
    ):
        forger = _forging_queryable(car)
        time.sleep(0.5)
        heard = _replies(analyst, bus.reason_key(CAR_A, "no-such-case"))
        forger.undeclare()
    assert [_is_forged(payload) for kind, payload in heard if kind == "ok"] == [True]


# ============================================================================ split roles


def _stop(proc: Serve) -> int:
    try:
        return proc.stop(timeout=20.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        return -9


def test_split_roles_work_through_the_production_router_acl(tmp_path, fleet, case_file_a) -> None:
    """router.json5's `service` rule is enough for the roles as separate clients: the reasoner
    claims over drarl/work/** and its liveliness token reaches the ingest role (status lists
    it); a vehicle's upload is reasoned and an analyst reads the reason. (In role `all` the roles
    sit on the router's own session, which the ACL never filters, so only this test exercises
    the `service` rule.) The ingest and reasoner roles read the same drarl.toml, whose `[zenoh]
    fleet` (/etc/drarl/fleet.json, absent here) they ignore: only the router merges the fleet."""
    port = free_port()
    config = _router_config(tmp_path / "router.json5", port, fleet.users, source="router.json5")
    svc = USERS["service"]
    env = {bus.USER_ENV: svc.user, bus.PASSWORD_ENV: svc.password}
    base = ["--config", "services/drarl.toml"]
    router = Serve(
        [*base, "--role", "router", "--zenoh-config", str(config), "--fleet", str(fleet.registry)],
        tmp_path / "router.log",
        env,
    )
    procs = [router]
    try:
        router.wait_ready(timeout=30.0)
        for role in ("ingest", "reasoner"):
            # the committed ingest.json5 / reasoner.json5 (from drarl.toml), endpoint overridden
            extra = ["--data", str(tmp_path / "data")] if role == "ingest" else []
            procs.append(
                Serve(
                    [*base, "--role", role, "--connect", endpoint(port), *extra],
                    tmp_path / f"{role}.log",
                    env,
                )
            )
        for proc in procs[1:]:
            proc.wait_ready(timeout=60.0)
        with closing(_open(fleet.creds[CAR_A], port)) as car:
            stored = client.upload_file(car, case_file_a)
        with closing(_open(USERS["analyst"], port)) as analyst:
            answers: list[dict] = []

            def reasoned() -> bool:
                answers.append(client.reason(analyst, stored.case_id, CAR_A))
                return "verdict" in answers[-1]

            done = _wait_until(reasoned, timeout=60.0, poll_s=0.5)
            roles = client.status(analyst)["roles"]
    finally:
        codes = [_stop(proc) for proc in reversed(procs)]
    logs = "\n".join(proc.text() for proc in procs)
    assert stored.status == "stored", stored.detail
    assert done, answers[-1]
    assert answers[-1]["verdict"] in ("policy_failure", "casual")
    assert {role.split("/")[0] for role in roles} == {"router", "ingest", "reasoner"}
    assert codes == [0, 0, 0], logs
