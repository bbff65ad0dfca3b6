"""Zenoh access control (issues #6, #15): a real secured router (mutual TLS + ACL generated from the key table)
and real client sessions over loopback. Who may write what is derived from ``KeySpec.publisher``, who may
receive what from ``security.CONSUMES``; identities are the common names of certificates of the stack's CA."""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from ballplate import pki, security
from ballplate_runtime.bus import BusConfig, Node, open_router
from ballplate_common import keys
from ballplate_common import messages as m

from .conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
WAIT = 10.0   # upper bound for waiting on deliveries; never asserted as a timing


# ------------------------------------------------------------------ the generator (pure)
def test_rights_are_derived_from_the_key_table():
    ids = security.identities()
    ns = "ballplate"
    jc, sp = keys.JOINT_COMMAND.key(ns), keys.PLATE_SETPOINT.key(ns)
    assert [n for n, i in ids.items() if jc in i.publishes] == ["servo"]
    assert [n for n, i in ids.items() if sp in i.publishes] == ["high-level"]
    assert set(ids["robot"].publishes) == {
        f"{ns}/robot/joint_state", f"{ns}/robot/camera/stereo", f"{ns}/robot/camera/calibration",
        f"{ns}/robot/arm/description", f"{ns}/robot/lifecycle", f"{ns}/sim/ground_truth", f"{ns}/clock/tick", f"{ns}/lifecycle/robot",
        f"{ns}/status/robot"}
    assert set(ids["servo"].publishes) == {jc, f"{ns}/servo/status", f"{ns}/clock/ack/servo", f"{ns}/lifecycle/servo",
                                           f"{ns}/status/servo"}
    assert set(ids["high-level"].publishes) == {
        sp, f"{ns}/highlevel/ball_estimate", f"{ns}/highlevel/status", f"{ns}/clock/ack/high-level",
        f"{ns}/lifecycle/high-level", f"{ns}/status/high-level"}
    assert set(ids["robot"].tokens) == {f"{ns}/alive/robot"}                   # the robot is no participant
    # a participant registers any incarnation of its own name
    assert set(ids["servo"].tokens) == {f"{ns}/alive/servo", f"{ns}/clock/participant/servo/*"}
    assert set(ids["launcher"].publishes) == {f"{ns}/lifecycle/launcher", f"{ns}/status/launcher"}
    # the fault injector: it may register with the clock and ack it, nothing else (issue #19)
    assert set(ids["faults"].publishes) == {f"{ns}/clock/ack/faults"}
    assert set(ids["faults"].tokens) == {f"{ns}/clock/participant/faults/*"}
    # every key's publisher role is held by someone, and no identity writes a wildcard (but the incarnation)
    for i in ids.values():
        assert not any("*" in k or "{" in k for k in i.publishes)
        assert all(k == f"{ns}/clock/participant/{i.name}/*" or not ("*" in k or "{" in k) for k in i.tokens)
    with pytest.raises(ValueError, match="unknown publisher role"):
        security.identities(roles={"x": ("robto",)})
    other = security.identities("stack2")
    assert keys.JOINT_COMMAND.key("stack2") in other["servo"].publishes


def test_generated_router_config_is_accepted_by_zenoh(tmp_path):
    st = security.write_secure_config(tmp_path, listen=["tls/127.0.0.1:0"])
    cfg = zenoh.Config.from_file(str(st.router_config_file))   # parses and type-checks the ACL block
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {n for sub in acl["subjects"] for n in sub["cert_common_names"]} == set(security.DEFAULT_IDENTITIES)
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str((tmp_path / "ca.pem").resolve())
    assert json.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file")) is None     # no passwords at all
    for f in tmp_path.iterdir():
        assert f.stat().st_mode & 0o077 == 0, f                                          # every file 0600
    assert sorted(f.name for f in tmp_path.glob("*.pem")) == sorted(
        f"{n}.pem" for n in ("ca", "router", *security.DEFAULT_IDENTITIES))
    assert st.env("servo") == {"BALLPLATE_ZENOH_TLS_CA": str((tmp_path / "ca.pem").resolve()),
                               "BALLPLATE_ZENOH_TLS_CERT": str((tmp_path / "servo.pem").resolve()),
                               "BALLPLATE_ZENOH_TLS_KEY": str((tmp_path / "servo.key").resolve())}
    with pytest.raises(ValueError, match="tls/ endpoints only"):
        security.router_config(security.identities(), "/secure", listen=["tcp/0.0.0.0:7447"])


def test_egress_rights_follow_what_each_identity_consumes():
    acl = security.access_control(security.identities())
    rules = {r["id"]: r for r in acl["rules"]}

    def received(name: str) -> set[str]:
        return set(rules[f"{name}:receive"]["key_exprs"])
    img, js = keys.STEREO_IMAGES.key(), keys.JOINT_STATE.key()
    assert img not in received("servo") and js in received("servo")
    assert img in received("high-level") and img in received("launcher")
    assert keys.JOINT_COMMAND.key() in received("robot") and img not in received("robot")
    assert received("faults") == {keys.CLOCK_TICK.key()}
    # nothing carrying data is forwarded to everyone: put/delete/reply egress rules are per identity
    for r in acl["rules"]:
        if "egress" in r["flows"] and set(r["messages"]) & {"put", "delete", "reply"}:
            assert r["id"].endswith(":receive"), r["id"]
    with pytest.raises(ValueError, match="consumes unknown key"):
        security.access_control(security.identities(), consumes={"servo": ("joint_stat",)})


def test_committed_secure_router_config_matches_the_generator():
    """deploy/secure/router.json5 is generated (ACL reviewable in the repo, no secrets): no drift."""
    committed = ROOT / "deploy" / "secure" / "router.json5"
    expected = security.render_json5(
        security.router_config(security.identities(), security.CONTAINER_SECURE_DIR), security.HEADER)
    assert committed.read_text() == expected, "regenerate: python deploy/gen_credentials.py --template"


# ------------------------------------------------------------------ real router, real sessions
@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    stack = security.write_secure_config(tmp_path_factory.mktemp("secure"), listen=[endpoint])
    router = open_router([endpoint], str(stack.router_config_file))
    try:
        yield stack, endpoint
    finally:
        router.close()


def node_as(secured, identity: str | None, name: str | None = None, tls: dict | None = None,
            timeout: float = 20.0) -> Node:
    """A Node named ``name`` (default: the identity) holding ``identity``'s certificate (None: the CA's
    certificate only, no client certificate); ``tls`` replaces the BusConfig TLS fields."""
    stack, endpoint = secured
    bus = BusConfig(connect=[endpoint])
    fields = tls if tls is not None else (stack.tls(identity) if identity is not None
                                          else {"tls_ca": stack.tls("servo")["tls_ca"]})
    for k, v in fields.items():
        setattr(bus, k, v)
    return Node(name or identity or "rogue", bus).open(timeout=timeout)


def drain(q, until, timeout=WAIT):
    """Collect events from ``q`` until ``until(collected)`` holds or ``timeout`` passes."""
    got = []
    deadline = time.monotonic() + timeout
    while not until(got) and time.monotonic() < deadline:
        try:
            got.append(q.get(timeout=0.1))
        except Exception:
            pass
    return got


@pytest.mark.parametrize("how", ["no certificate", "another CA", "plain tcp", "key of another identity"])
def test_no_session_without_a_valid_certificate(secured, tmp_path, how):
    stack, endpoint = secured
    own = stack.tls("servo")
    if how == "no certificate":
        tls = {"tls_ca": own["tls_ca"]}
    elif how == "another CA":        # a certificate named "servo", from a CA the router does not trust
        other = pki.init(tmp_path / "other", ["servo"])
        tls = {"tls_ca": own["tls_ca"], "tls_cert": str(other.cert("servo")), "tls_key": str(other.key("servo"))}
    elif how == "key of another identity":
        tls = {**own, "tls_key": stack.tls("robot")["tls_key"]}
    else:
        tls = {}
    bus = BusConfig(connect=[endpoint.replace("tls/", "tcp/")] if how == "plain tcp" else [endpoint])
    for k, v in tls.items():
        setattr(bus, k, v)
    with pytest.raises(ConnectionError, match="cannot reach"):
        Node("rogue", bus).open(timeout=1.5)


ROGUE_SEQ = 100_000   # rogue messages are valid (they would pass validation) and carry seq >= ROGUE_SEQ


def test_only_the_servo_moves_the_arm_and_only_the_high_level_tilts_the_plate(secured):
    robot = node_as(secured, "robot")
    servo = node_as(secured, "servo")
    hl = node_as(secured, "high-level")
    rogue = node_as(secured, "high-level", name="rogue")       # valid credentials of another service
    impostor = node_as(secured, "servo", name="impostor")      # the servo's credentials, wrong direction
    try:
        robot.subscribe(keys.JOINT_COMMAND)
        robot_sp: list = []
        observer = node_as(secured, "launcher")                    # an observer of the setpoints (the recorder's)
        observer.subscribe(keys.PLATE_SETPOINT, robot_sp.append)
        servo.subscribe(keys.PLATE_SETPOINT)
        hl.subscribe(keys.JOINT_STATE)
        legit_cmd = servo.publisher(keys.JOINT_COMMAND)
        legit_sp = hl.publisher(keys.PLATE_SETPOINT)
        legit_js = robot.publisher(keys.JOINT_STATE)
        n = 200
        stop_rogue = threading.Event()
        attempts = {"n": 0}

        def rogue_loop():
            s = rogue.session
            raw_jc = s.declare_publisher(keys.JOINT_COMMAND.key())
            wild = [keys.JOINT_COMMAND.key().rsplit("/", 1)[0] + "/*", "ballplate/**", "ballplate/robot/**"]
            try:
                while not stop_rogue.is_set():
                    k = ROGUE_SEQ + attempts["n"]
                    bad = m.encode(m.JointCommand(stamp=1.0, seq=k, position=[1.0] * 7, velocity=[0.0] * 7))
                    raw_jc.put(bad)
                    for w in wild:
                        s.put(w, bad)
                    impostor.session.put(keys.PLATE_SETPOINT.key(), m.encode(
                        m.PlateSetpoint(stamp=1.0, seq=k, roll=0.2, pitch=0.2)))
                    impostor.session.put(keys.JOINT_STATE.key(), m.encode(m.JointState(
                        stamp=1.0, seq=k, name=["j"] * 7, position=[0.5] * 7, velocity=[0.0] * 7, effort=[0.0] * 7)))
                    attempts["n"] += 1
                    time.sleep(0.002)
            finally:
                raw_jc.undeclare()

        t = threading.Thread(target=rogue_loop, daemon=True)
        time.sleep(0.3)          # subscriptions propagated
        t.start()
        for i in range(n):       # the legitimate traffic, while the rogues keep trying
            legit_cmd.put(m.JointCommand(stamp=i * 0.005, seq=i, position=[0.001 * i] * 7, velocity=[0.0] * 7))
            legit_sp.put(m.PlateSetpoint(stamp=i * 0.005, seq=i, roll=0.0, pitch=0.0001 * i))
            legit_js.put(m.JointState(stamp=i * 0.005, seq=i, name=["j"] * 7, position=[0.0] * 7,
                                      velocity=[0.0] * 7, effort=[0.0] * 7))
            time.sleep(0.002)
        legit = lambda g: sum(e.msg.seq < n for e in g) >= n  # noqa: E731
        cmds = drain(robot.events, legit)
        sps = drain(servo.events, legit)
        jss = drain(hl.events, legit)
        time.sleep(0.3)          # rogue traffic in flight would have arrived by now
        stop_rogue.set()
        t.join(5)
        cmds += drain(robot.events, lambda g: False, timeout=0.3)
        sps += drain(servo.events, lambda g: False, timeout=0.3)
        jss += drain(hl.events, lambda g: False, timeout=0.3)
        assert attempts["n"] > 10                                  # the rogues really tried, meanwhile
        assert [e.msg.seq for e in cmds] == list(range(n))         # every legit joint command, in order, no rogue one
        assert [e.msg.seq for e in sps] == list(range(n))          # the high level's setpoints, not the impostor's
        assert [e.msg.seq for e in robot_sp] == list(range(n))
        assert [e.msg.seq for e in jss] == list(range(n))          # the robot's joint states, not the impostor's
        for nd in (robot, servo, hl):
            assert nd.rejections.total == 0
    finally:
        for nd in (impostor, rogue, hl, servo, robot, observer):
            nd.close()


def test_the_rogue_can_still_do_its_own_job(secured):
    """Valid high-level credentials keep the high level's rights: plate setpoints reach the servo."""
    servo = node_as(secured, "servo")
    rogue = node_as(secured, "high-level", name="rogue")
    try:
        servo.subscribe(keys.PLATE_SETPOINT)
        time.sleep(0.3)
        rogue.publisher(keys.PLATE_SETPOINT).put(m.PlateSetpoint(stamp=0.0, seq=7, roll=0.01, pitch=0.0))
        got = drain(servo.events, lambda g: len(g) >= 1)
        assert [e.msg.seq for e in got] == [7]
    finally:
        rogue.close()
        servo.close()


def test_nobody_fakes_a_lockstep_participant_or_another_nodes_liveliness(secured):
    robot = node_as(secured, "robot")
    hl = node_as(secured, "high-level")
    try:
        parts, alive = [], []
        robot.watch_liveliness(keys.CLOCK_PARTICIPANT, parts.append)
        robot.watch_liveliness(keys.NODE_ALIVE, alive.append)
        # the servo is not up: the high level tries to register as it, and as an extra participant
        hl.declare_token(keys.CLOCK_PARTICIPANT, node="servo", incarnation="1")
        hl.declare_token(keys.CLOCK_PARTICIPANT, node="ghost", incarnation="1")
        hl.declare_token(keys.NODE_ALIVE, node="servo")
        hl.declare_token(keys.CLOCK_PARTICIPANT, node="high-level", incarnation="1")       # its own: allowed
        drain_until = time.monotonic() + WAIT
        while time.monotonic() < drain_until and not any(e.key.endswith("/high-level/1") for e in parts):
            time.sleep(0.05)
        time.sleep(0.3)
        assert {e.key.rsplit("/", 2)[-2] for e in parts} == {"high-level"}
        assert "servo" not in {e.key.rsplit("/", 1)[-1] for e in alive}
        seen: set[str] = set()
        deadline = time.monotonic() + WAIT
        while not {"robot", "high-level"} <= seen and time.monotonic() < deadline:
            seen = robot.alive_nodes()                               # liveliness query through the router
        assert {"robot", "high-level"} <= seen and "servo" not in seen
    finally:
        hl.close()
        robot.close()


def test_only_the_robot_answers_calibration_queries(secured):
    robot = node_as(secured, "robot")
    rogue = node_as(secured, "high-level", name="rogue")
    servo = node_as(secured, "high-level")           # the querier: the high level consumes the calibration
    try:
        key = keys.STEREO_CALIBRATION.key()
        robot.session.declare_queryable(key, lambda q: q.reply(key, b"robot"))
        rogue.session.declare_queryable(key, lambda q: q.reply(key, b"rogue"))
        time.sleep(0.3)
        answers = []
        for _ in range(3):
            answers += [r.ok.payload.to_bytes() for r in servo.session.get(key, target=zenoh.QueryTarget.ALL,
                                                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0) if r.ok is not None]
        assert answers == [b"robot"] * 3
    finally:
        for nd in (servo, rogue, robot):
            nd.close()


def test_the_fault_injector_may_register_and_ack_only(secured):
    """Issue #19: the injector's identity joins the clock (token, ack) and can do nothing else."""
    robot = node_as(secured, "robot")
    faults = node_as(secured, "faults")
    try:
        parts, got = [], []
        robot.watch_liveliness(keys.CLOCK_PARTICIPANT, parts.append)
        robot.subscribe(keys.CLOCK_ACK, got.append, wildcard=True)
        robot.subscribe(keys.JOINT_COMMAND, got.append)
        # observers that do receive these keys (egress): a servo the ticks, the launcher the lifecycles
        tick_obs, life_obs = node_as(secured, "servo", name="tick-observer"), node_as(secured, "launcher")
        tick_obs.subscribe(keys.CLOCK_TICK, got.append)
        life_obs.subscribe(keys.NODE_LIFECYCLE, got.append, wildcard=True)
        time.sleep(0.3)
        faults.declare_token(keys.CLOCK_PARTICIPANT, node="faults", incarnation="1")     # allowed
        faults.declare_token(keys.CLOCK_PARTICIPANT, node="servo", incarnation="1")      # not
        s = faults.session
        for k in range(20):
            s.put(keys.CLOCK_ACK.key(node="faults"),
                  m.encode(m.ClockAck(stamp=0.0, seq=k, participant="faults", incarnation="1")))
            s.put(keys.CLOCK_ACK.key(node="servo"),
                  m.encode(m.ClockAck(stamp=0.0, seq=k, participant="servo", incarnation="1")))
            s.put(keys.JOINT_COMMAND.key(), m.encode(m.JointCommand(stamp=0.0, seq=k, position=[0.0] * 7,
                                                                     velocity=[0.0] * 7)))
            s.put(keys.CLOCK_TICK.key(), m.encode(m.ClockTick(stamp=0.0, seq=k, period=0.005)))
            s.put(keys.NODE_LIFECYCLE.key(node="faults"),
                  m.encode(m.LifecycleState(stamp=0.0, node="faults", state="active")))
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline and sum(e.key_name == keys.CLOCK_ACK.name for e in got) < 20:
            time.sleep(0.05)
        time.sleep(0.3)
        assert {e.key.rsplit("/", 2)[-2] for e in parts} == {"faults"}
        assert [e.key for e in got] == [keys.CLOCK_ACK.key(node="faults")] * 20, {e.key for e in got}
    finally:
        tick_obs.close()
        life_obs.close()
        faults.close()
        robot.close()
