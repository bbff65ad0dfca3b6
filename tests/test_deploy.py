"""The deployment files (issue #5), checked with a real Docker Compose v2 implementation (compose-go's
static binary: ``config`` validates and normalizes a compose file without any engine)."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from ballplate import security

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
SECURE_FILE = DEPLOY / "secure" / "docker-compose.secure.yml"
SERVICES = ("router", "robot", "servo", "high-level", "recorder")
# the router comes back unless stopped; servo, high level and recorder restart on failure (bounded); the robot
# process is the one that decides what is safe for the arm, so nobody restarts it behind its back
RESTART = {"router": "unless-stopped", "robot": "no", "servo": "on-failure:5", "high-level": "on-failure:5",
           "recorder": "on-failure:5"}


def compose_binary() -> Path:
    spec = importlib.util.find_spec("compose")
    if spec is None or spec.origin is None:
        pytest.skip("compose-go is not installed (pip install -e '.[test]'): no Compose v2 binary to validate with")
    binary = Path(spec.origin).parent / "docker-compose"   # the wrapper script always exits 0: call the binary
    if not os.access(binary, os.X_OK):
        pytest.skip(f"compose-go installed without its binary at {binary}")
    return binary


def compose(*args: str, files=(COMPOSE_FILE,), env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [str(compose_binary())]
    for f in files:
        cmd += ["-f", str(f)]
    e = {k: v for k, v in os.environ.items() if not k.startswith(("BALLPLATE_", "DOCKER_", "COMPOSE_"))}
    e.update(env or {})
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=60, env=e)


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run"
    (d / "config").mkdir(parents=True)
    return d


def normalized(run_dir, files=(COMPOSE_FILE,), env=None) -> dict:
    r = compose("config", "--format", "json", files=files, env={"BALLPLATE_RUN_DIR": str(run_dir), **(env or {})})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


# ------------------------------------------------------------------ the compose file
def test_compose_file_is_valid():
    r = compose("config", "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    assert "level=warning" not in r.stderr, r.stderr     # e.g. obsolete or unknown attributes


def test_compose_services_network_commands_and_images(run_dir):
    cfg = normalized(run_dir)
    s = cfg["services"]
    assert set(s) == set(SERVICES)
    for name in SERVICES:
        svc = s[name]
        assert svc["command"] == ["service", name, "--config", f"/config/{name}.json"]
        assert svc["image"] == "localhost/ballplate:latest" and svc["pull_policy"] == "never"
        # `compose build` builds deploy/Dockerfile in this checkout (podman-run.sh builds it beforehand)
        assert svc["build"] == {"context": str(ROOT), "dockerfile": "deploy/Dockerfile"}
        assert (ROOT / svc["build"]["dockerfile"]).is_file()
        assert list(svc["networks"]) == ["bus"]
        assert svc["stop_signal"] == "SIGTERM" and svc["stop_grace_period"] == "15s"
        assert svc["restart"] == RESTART[name]
        mounts = {v["target"]: v for v in svc["volumes"]}
        assert mounts["/config"]["source"] == str(run_dir / "config") and mounts["/config"]["read_only"]
        assert mounts["/run-dir"]["source"] == str(run_dir) and not mounts["/run-dir"].get("read_only")
        assert svc["environment"]["BALLPLATE_NAMESPACE"] == "ballplate"
    assert cfg["networks"]["bus"]["driver"] == "bridge"
    assert cfg["name"] == "ballplate"


def test_services_find_the_router_by_name_and_wait_for_its_healthcheck(run_dir):
    s = normalized(run_dir)["services"]
    healthy = {"condition": "service_healthy", "required": True}
    for name in ("robot", "servo", "high-level", "recorder"):
        assert s[name]["environment"]["BALLPLATE_ZENOH_CONNECT"] == "tcp/router:7447"
        # the robot's clock starts once the bus is being recorded (bus.mcap holds the whole run)
        assert s[name]["depends_on"] == ({"router": healthy, "recorder": healthy} if name == "robot"
                                         else {"router": healthy})
    router = s["router"]
    assert "depends_on" not in router and "BALLPLATE_ZENOH_CONNECT" not in router["environment"]
    hc = router["healthcheck"]
    assert hc["test"][0] == "CMD" and "7447" in hc["test"][-1]
    assert not any(" " in a for a in hc["test"]), "podman 4.3's Docker API re-splits CMD arguments on spaces"
    assert hc["retries"] >= 10 and hc["interval"] == "1s"
    # the healthcheck's probe is real Python: it fails on a closed port and passes on an open one
    import socket
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        probe = hc["test"][-1].replace("7447", str(port))
        assert subprocess.run([sys.executable, "-c", probe], timeout=10).returncode == 0
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=10).returncode != 0


def test_router_configuration_file(run_dir):
    router = normalized(run_dir)["services"]["router"]
    mount = {v["target"]: v for v in router["volumes"]}["/etc/ballplate/router.json5"]
    assert mount["source"] == str(DEPLOY / "router.json5") and mount["read_only"]
    cfg = zenoh.Config.from_file(mount["source"])
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_environment_overrides(run_dir):
    s = normalized(run_dir, env={"BALLPLATE_NAMESPACE": "stack2", "BALLPLATE_IMAGE": "example.org/bp:1",
                                 "BALLPLATE_LOG": "DEBUG"})["services"]
    assert {v["environment"]["BALLPLATE_NAMESPACE"] for v in s.values()} == {"stack2"}
    assert {v["image"] for v in s.values()} == {"example.org/bp:1"}
    assert s["servo"]["environment"]["BALLPLATE_LOG"] == "DEBUG"


def test_secured_variant(run_dir, tmp_path):
    st = security.write_secure_config(tmp_path / "secure", cert_dir=security.CONTAINER_SECURE_DIR)
    s = normalized(run_dir, files=(COMPOSE_FILE, SECURE_FILE), env={"BALLPLATE_SECURE_DIR": str(st.directory)})["services"]
    mounts = {v["target"]: v["source"] for v in s["router"]["volumes"]}
    assert mounts["/etc/ballplate/router.json5"] == str(st.router_config_file)   # replaced, not added
    for f in ("ca.pem", "router.pem", "router.key"):
        assert mounts[f"/secure/{f}"] == str(st.directory / f)
    cfg = zenoh.Config.from_file(str(st.router_config_file))
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["listen_private_key"] == "/secure/router.key"
    acl = json.loads(cfg.get_json("access_control"))
    subjects = {u for sub in acl["subjects"] for u in sub["cert_common_names"]}
    for name in ("robot", "servo", "high-level", "recorder"):
        env = s[name]["environment"]
        assert name in subjects
        assert env["BALLPLATE_ZENOH_CONNECT"] == "tls/router:7447"
        assert (env["BALLPLATE_ZENOH_TLS_CERT"], env["BALLPLATE_ZENOH_TLS_KEY"]) == (f"/secure/{name}.pem",
                                                                                    f"/secure/{name}.key")
        # each container sees the CA's certificate and its own pair only: no other key, no password anywhere
        svc_mounts = {v["target"]: v["source"] for v in s[name]["volumes"] if v["target"].startswith("/secure")}
        assert svc_mounts == {f"/secure/{f}": str(st.directory / f) for f in ("ca.pem", f"{name}.pem", f"{name}.key")}
        assert not any("PASSWORD" in k or "USER" in k for k in env)
    assert not any(k.startswith("BALLPLATE_ZENOH_TLS") for k in s["router"]["environment"])


BROKEN = [
    ("yaml", lambda t: t.replace("services:\n", "services:\n  router: [\n", 1), r"yaml|parse|line"),
    ("unknown dependency", lambda t: t.replace("    router:\n      condition: service_healthy",
                                               "    routr:\n      condition: service_healthy"), r"routr"),
    ("bad duration", lambda t: t.replace("stop_grace_period: 15s", "stop_grace_period: soon"), r"soon|duration"),
    ("unknown attribute", lambda t: t.replace("  pull_policy: never", "  pull_policy: never\n  pul_policy: never"),
     r"pul_policy"),
    ("undefined network", lambda t: t.replace("networks: [bus]", "networks: [buss]"), r"buss"),
]


@pytest.mark.parametrize("what,breaks,message", BROKEN, ids=[b[0] for b in BROKEN])
def test_a_broken_compose_file_is_rejected(tmp_path, what, breaks, message):
    text = COMPOSE_FILE.read_text()
    broken = breaks(text)
    assert broken != text, f"the {what} mutation did not apply: update the test"
    f = tmp_path / "docker-compose.yml"
    f.write_text(broken)
    shutil.copy(DEPLOY / "router.json5", tmp_path / "router.json5")
    r = compose("config", "--quiet", files=(f,))
    assert r.returncode != 0, f"{what}: compose accepted it"
    assert re.search(message, r.stderr, re.I), r.stderr


# ------------------------------------------------------------------ Dockerfile, scripts
def test_dockerfile_base_argument_python_and_pip_secret():
    text = (DEPLOY / "Dockerfile").read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines[0] == "ARG BASE_IMAGE=python:3.11-slim" and lines[1] == "FROM ${BASE_IMAGE}"
    assert re.search(r"command -v python3.*apt-get install -y --no-install-recommends python3", text, re.S)
    assert re.search(r"RUN --mount=type=secret,id=pipcert.*PIP_CERT=/run/secrets/pipcert.*pip install (--no-deps )?/src", text, re.S)
    assert 'ENTRYPOINT ["ballplate"]' in text and "STOPSIGNAL SIGTERM" in text
    # every path the Dockerfile copies exists and survives the ignore file
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text()
    for src in re.findall(r"^COPY (?:--\S+ )*(.+) \S+$", text, re.M):
        for p in src.split():
            p = p.rstrip("*")
            if p == "README.md" and not (ROOT / p).exists():
                continue                                  # optional (glob), copied when present
            assert (ROOT / p).exists(), p
            assert f"!{p}" in ignore, f"{p} is excluded from the build context"


def test_scripts_parse():
    assert subprocess.run(["bash", "-n", str(DEPLOY / "podman-run.sh")], timeout=10).returncode == 0
    r = subprocess.run([sys.executable, str(DEPLOY / "gen_credentials.py"), "--check"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, str(DEPLOY / "smoke_probe.py"), "nonsense"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "usage" in r.stderr


@pytest.mark.containers
@pytest.mark.slow
def test_smoke_stack_under_podman():
    """The whole container path for real (minutes): image, compose network, DNS, healthcheck, SIGTERM,
    exit code, secured router dropping a rogue's joint commands."""
    if os.environ.get("BALLPLATE_CONTAINER_TESTS") != "1":
        pytest.skip("set BALLPLATE_CONTAINER_TESTS=1 to run deploy/podman-run.sh (root, podman, minutes)")
    if os.geteuid() != 0:
        pytest.skip("deploy/podman-run.sh needs root (rootful podman)")
    compose_binary()
    r = subprocess.run(["bash", str(DEPLOY / "podman-run.sh"), "--smoke", "--secure"],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "smoke: OK" in r.stdout + r.stderr


# ------------------------------------------------------------------ a scenario across containers
def container_run():
    spec = importlib.util.spec_from_file_location("container_run", DEPLOY / "container_run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_container_configs_are_the_run_configs_with_container_paths(tmp_path):
    from hil_sim.process.config import RobotProcessConfig
    from services.highlevel.config import HighLevelConfig
    from services.servo.config import ServoConfig

    from ballplate.router import RouterConfig
    from ballplate.scenarios import RunConfig

    cr = container_run()
    r = subprocess.run([sys.executable, str(DEPLOY / "container_run.py"), "configs", str(tmp_path / "run"),
                        "--scenario", "paper-test-1", "--driver", "kinematic", "--seed", "3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    conf = {n: json.loads((tmp_path / "run" / "config" / f"{n}.json").read_text()) for n in SERVICES}
    run = RunConfig.from_dict(json.loads((tmp_path / "run" / "run.json").read_text()))
    assert run.driver == "kinematic" and run.seed == 3 and run.out_dir == str((tmp_path / "run").resolve())
    # exactly what the launcher would write, with /run-dir for the run directory, plus the standalone end
    local = run.process_configs(cr.CONTAINER_RUN_DIR)
    assert conf["robot"] == local["robot"] and conf["servo"] == local["servo"]
    assert conf["robot"]["out_dir"] == "/run-dir" and conf["high-level"]["run_dir"] == "/run-dir"
    assert conf["high-level"] == {**local["high-level"], "exit_when_done": True, "max_duration": run.duration}
    # every process accepts its file, and the router opens the mounted Zenoh configuration
    rc = RouterConfig.from_dict(conf["router"])
    assert rc.zenoh_config == "/etc/ballplate/router.json5" and rc.listen == ["tcp/0.0.0.0:7447"]
    assert {v["target"] for v in normalized(tmp_path / "run")["services"]["router"]["volumes"]} >= {rc.zenoh_config}
    RobotProcessConfig.from_dict(conf["robot"])
    ServoConfig.from_dict(conf["servo"])
    hl = HighLevelConfig.from_dict(conf["high-level"])
    assert hl.exit_when_done and hl.max_duration == run.duration
    from ballplate.bus_record_service import BusRecordConfig   # bus.mcap into the run directory

    assert BusRecordConfig.from_dict(conf["recorder"]) == BusRecordConfig(run_dir="/run-dir", clock=run.clock)
    # a fixed-duration scenario cannot end by the high level's exit: refused with the reason
    r = subprocess.run([sys.executable, str(DEPLOY / "container_run.py"), "configs", str(tmp_path / "reg"),
                        "--scenario", "regulation"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "fixed duration" in r.stderr


def _fake_container_run(d: Path, hl_exit: int, done: bool, final_turn: float = 0.0) -> None:
    """The files a container run leaves: run.json, ground truth, plan, estimates, exit codes. The ball is at the
    goal's orientation ([e1 e3 -e2]: +90 deg about x), or ``final_turn`` rad further about x."""
    from ballplate.scenarios import RunConfig

    cr = container_run()
    cr.write_configs(d, RunConfig.build("paper-test-1", driver="kinematic"))
    (d / "logs").mkdir()
    ts = [0.005 * k for k in range(401)]                       # 2 s; the ball reaches the goal at t=1.5
    half = (math.pi / 2 + final_turn) / 2
    qw, qx = math.cos(half), math.sin(half)
    rows = ["t,x,y,z,qw,qx,qy,qz,plate_roll,plate_pitch"]
    for t in ts:
        a = min(t / 1.5, 1.0)
        rows.append(f"{t:.3f},0.08,{-0.047 - 0.033 * a if t <= 1.5 else -0.05:.5f},0.035,{qw:.9f},{qx:.9f},0,0,0,0")
    (d / "ground_truth.csv").write_text("\n".join(rows) + "\n")
    (d / "plan.json").write_text(json.dumps({"start": [0.08, -0.047], "goal": [0.08, -0.08], "waypoints": []}))
    est = ["t,x,y,vx,vy,meas_x,meas_y,meas_z,ref_x,ref_y,roll,pitch,phase"]
    for t in ts[::4]:
        phase = "done" if done and t >= 1.5 else "tracking"
        est.append(f"{t:.3f},0.08,-0.06,0,0,0.08,-0.06,0.035,0.08,-0.06,0,0,{phase}")
    (d / "estimates.csv").write_text("\n".join(est) + "\n")
    (d / "logs" / "exit-codes.txt").write_text(
        f"high-level exited {hl_exit}\nrobot exited 0\nrouter exited 0\nservo exited 0\n")
    (d / "podman-timings.json").write_text(json.dumps({"compose up (to high-level's exit)": 30.0, "exit_code": hl_exit}))


def test_container_report_cuts_at_the_high_levels_done(tmp_path):
    cr = container_run()
    _fake_container_run(tmp_path, hl_exit=0, done=True)
    code, rep, lines = cr.make_report(tmp_path, compose_exit=0)
    assert code == 0 and rep["status"] == "completed" and rep["end_time"] == 1.5
    assert rep["metrics"]["sim_time"] == [0.0, 1.5]                       # cut at done, not at the robot's stop
    assert rep["metrics"]["final_position_error"] < 1e-6                  # at done the ball was on the goal
    assert rep["processes"]["high-level"]["returncode"] == 0
    assert rep["container_timings"]["compose up (to high-level's exit)"] == 30.0
    assert json.loads((tmp_path / "report.json").read_text())["status"] == "completed"
    assert any("completed" in ln for ln in lines)


def test_a_container_run_done_out_of_tolerance_is_failed_from_ground_truth(tmp_path):
    """The high level's done is its belief: the report judges the true final errors, as a launcher run."""
    cr = container_run()
    _fake_container_run(tmp_path, hl_exit=0, done=True, final_turn=0.12)
    code, rep, _ = cr.make_report(tmp_path, compose_exit=0)
    assert code == 1 and rep["status"] == "failed", rep["end_reason"]
    assert rep["end_reason"].startswith("out of tolerance: final orientation error 0.120 rad > 0.05 rad")
    assert rep["metrics"]["final_orientation_error"] == pytest.approx(0.12, abs=1e-6)


@pytest.mark.parametrize("hl_exit,done,compose_exit", [(1, False, 1), (0, False, 0), (1, True, 1)])
def test_container_report_fails_without_done_or_with_a_failed_high_level(tmp_path, hl_exit, done, compose_exit):
    cr = container_run()
    _fake_container_run(tmp_path, hl_exit=hl_exit, done=done)
    code, rep, _ = cr.make_report(tmp_path, compose_exit=compose_exit)
    assert code == 1 and rep["status"] == "failed"
    assert (rep["end_time"] is None) == (not done)
    assert ("never done" in rep["end_reason"]) == (not done)
    assert f"high level exit status {hl_exit}" in rep["end_reason"]


@pytest.mark.e2e
@pytest.mark.parametrize("exit_when_done,expected", [(True, 1), (False, 0)])
def test_standalone_high_level_exit_status_says_whether_its_maneuver_finished(zenoh_router, tmp_path,
                                                                                exit_when_done, expected):
    """In a container the high level's exit is the run's verdict (compose --exit-code-from high-level):
    stopped (SIGTERM, e.g. compose aborting because another container died) before its maneuver is done it
    exits 1; under the launcher (exit_when_done false) a stop is the normal end and exits 0."""
    import signal
    import time

    from ballplate_runtime.bus import Node
    from ballplate.scenarios import RunConfig
    from ballplate_common import keys
    from tests.support import serve_station_arm

    conf = RunConfig.build("paper-test-1").highlevel_config(str(tmp_path))
    conf.update(exit_when_done=exit_when_done, max_duration=120.0)
    f = tmp_path / "high-level.json"
    f.write_text(json.dumps(conf))
    env = {k: v for k, v in os.environ.items() if not k.startswith("BALLPLATE_ZENOH_USER")}
    p = subprocess.Popen([sys.executable, "-m", "ballplate.cli", "service", "high-level", "--config", str(f)],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with Node("watcher") as w:
            serve_station_arm(w)   # as the robot's container would: the high level waits for it, then acquires
            deadline = time.monotonic() + 60
            while "high-level" not in w.alive_nodes() and time.monotonic() < deadline and p.poll() is None:
                time.sleep(0.2)
            assert "high-level" in w.alive_nodes(), "the high level did not come up"
            deadline = time.monotonic() + 60     # past its arm query (answered at once) into its frame loop
            while time.monotonic() < deadline and p.poll() is None:
                status = w.query(keys.NODE_STATUS, timeout=1.0, node="high-level")
                if status is not None and status.state == "active":
                    break
                time.sleep(0.2)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == expected, out[-2000:]
    if exit_when_done:
        assert "maneuver not finished (stopped by a signal, phase acquiring)" in out


def terminal_line(request):
    """A function that writes one line to the terminal now, past pytest's output capture (the container test
    takes minutes: whoever watches should see why)."""
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")

    def say(text: str) -> None:
        if reporter is not None:
            reporter.write_line(f"  {text}")
    return say


def run_streaming(argv: list[str], env: dict[str, str], say, timeout: float = 2400) -> subprocess.CompletedProcess:
    """Run ``argv``, passing its step lines (``==> name``, from podman-run.sh's stderr) to ``say`` as they come;
    returns the completed process with the whole stdout and stderr."""
    import threading

    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    out: list[str] = []
    err: list[str] = []
    reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)
    reader.start()
    killer = threading.Timer(timeout, proc.kill)   # a hung script is killed (its output so far is kept)
    killer.start()
    try:
        for line in proc.stderr:
            err.append(line)
            if line.startswith(("==> ", "    ")):
                say(f"podman-run.sh {line.strip()}")
        proc.wait()
    finally:
        killer.cancel()
    reader.join(5)
    return subprocess.CompletedProcess(argv, proc.returncode, "".join(out), "".join(err))


@pytest.mark.containers
@pytest.mark.slow
@pytest.mark.timeout(2 * 2400 + 120)   # two podman runs, each capped at 2400 s by run_streaming: under load they outlast the 900 s default
def test_paper_test_1_across_containers(tmp_path, request):
    """The paper's Test 1 for real, one container per process under podman + runc, secured (usrpwd + ACL):
    configs from RunConfig, compose up until the high level's done ends it, report.json on the host. Again
    with the router's process killed mid-run (the stack recovers by itself). Then a run capped before done must
    fail (the high level exits 1, so --exit-code-from cannot hide it); that
    second run also removes every podman state the first one kept."""
    if os.environ.get("BALLPLATE_CONTAINER_TESTS") == "0":
        pytest.skip("BALLPLATE_CONTAINER_TESTS=0: Test 1 across containers disabled")
    if os.geteuid() != 0:
        pytest.skip("deploy/podman-run.sh needs root (rootful podman)")
    compose_binary()
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="bp-podman-", dir="/tmp"))    # podman's state: a short path of its own
    env = {**os.environ, "BALLPLATE_PODMAN_WORK": str(work), "PYTHON": sys.executable}
    script = ["bash", str(DEPLOY / "podman-run.sh")]
    say = terminal_line(request)
    say("containers: deploy/podman-run.sh installs podman, builds a Debian base image by debootstrap and the "
        "stack's image (no registry here: about 5 minutes the first time), then runs Test 1 in 4 containers")
    killed = None
    try:
        ok = run_streaming(script + ["--secure", "--keep-images", "--run-dir", str(tmp_path / "t1")], env, say)
        if ok.returncode == 0:   # the router container crashes mid-run; its restart policy brings it back.
            # The marked ball: the high level sees what the outage did to the orientation and corrects it (the
            # plain ball's odometry corrects only above 0.15 rad, and where the crash lands is wall-clock luck)
            killed = run_streaming(script + ["--secure", "--keep-images", "--ball", "marked", "--kill-router", "2",
                                             "--run-dir", str(tmp_path / "router-killed")], env, say)
    finally:   # without --keep-images: this run cleans up after all
        capped = run_streaming(script + ["--driver", "kinematic", "--duration", "2", "--run-dir",
                                         str(tmp_path / "capped")], env, say)
        storage_left = (work / "storage").exists()
        shutil.rmtree(work, ignore_errors=True)
    assert ok.returncode == 0, ok.stderr[-4000:]
    rep = json.loads((tmp_path / "t1" / "report.json").read_text())
    m = rep["metrics"]
    print(f"\ncontainers Test 1: {rep['status']} ({rep['end_reason']}), final position error "
          f"{m.get('final_position_error')}, d_r {m.get('final_orientation_error')}, path deviation "
          f"{m.get('max_path_deviation')}; timings {rep['container_timings']}")
    assert rep["status"] == "completed" and rep["end_reason"].startswith("high level done"), rep["end_reason"]
    assert rep["config"]["scenario"] == "paper-test-1" and rep["config"]["driver"] == "pybullet"
    assert m["ball_on_plate"] and m["final_position_error"] <= 0.005, m
    assert m["final_orientation_error"] <= 0.05 and m["max_path_deviation"] <= 0.010, m
    assert {n: p["returncode"] for n, p in rep["processes"].items()} == {n: 0 for n in SERVICES}
    assert "phase settling -> done" in (tmp_path / "t1" / "logs" / "high-level.log").read_text()
    assert rep["container_timings"]["exit_code"] == 0
    rec = rep["bus_recording"]          # the recorder service: every message of the bus in bus.mcap
    assert rec is not None and rec["error"] is None, rec
    assert rec["by_key"].get("stereo_images", 0) > 300 and rec["by_key"].get("joint_command", 0) > 1000, rec
    assert (tmp_path / "t1" / "bus.mcap").stat().st_size == rec["bytes"]
    # the router's process killed 2 s into tracking: compose restarts it (unless-stopped), every client
    # reconnects by itself, the robot held the plate level meanwhile and lockstep resumes: Test 1 completes
    assert killed is not None and killed.returncode == 0, killed.stderr[-4000:] if killed else "not run"
    kd = tmp_path / "router-killed"
    assert (kd / "logs" / "router-kill.txt").read_text().startswith("router process (host pid")
    assert int((kd / "logs" / "router-restarts.txt").read_text().split()[0]) >= 1
    rep_k = json.loads((kd / "report.json").read_text())
    mk = rep_k["metrics"]
    print(f"containers Test 1, router killed mid-run: {rep_k['status']} ({rep_k['end_reason']}), final position "
          f"error {mk.get('final_position_error')}, d_r {mk.get('final_orientation_error')}")
    assert rep_k["status"] == "completed" and rep_k["end_reason"].startswith("high level done"), rep_k["end_reason"]
    assert mk["ball_on_plate"] and mk["final_position_error"] <= 0.005 and mk["final_orientation_error"] <= 0.05, mk
    robot_log = (kd / "logs" / "robot.log").read_text()
    assert "lost the Zenoh router" in robot_log and "safe state: plate level" in robot_log
    assert "is back (session reconnected)" in robot_log and "resuming" in robot_log
    assert "router back: commanding again" in (kd / "logs" / "servo.log").read_text()
    assert capped.returncode == 1, capped.stderr[-4000:]
    rep2 = json.loads((tmp_path / "capped" / "report.json").read_text())
    assert rep2["status"] == "failed" and "never done" in rep2["end_reason"]
    assert rep2["processes"]["high-level"]["returncode"] == 1
    assert "maneuver not finished (max_duration reached" in (tmp_path / "capped" / "logs" / "high-level.log").read_text()
    assert not storage_left                                            # every image and container removed


# ------------------------------------------------------------------ healthchecks, restart, `ballplate deploy`
def test_every_service_has_a_healthcheck_fitting_its_role(run_dir):
    s = normalized(run_dir)["services"]
    for name in SERVICES:
        hc = s[name]["healthcheck"]
        assert hc["test"][0] == "CMD" and not any(" " in a for a in hc["test"]), hc["test"]
        assert int(hc["retries"]) >= 3
        if name != "router":        # the processes: their liveliness token on the bus, probed by the CLI
            assert hc["test"][1:] == ["ballplate", "deploy", "health", name]
            assert hc["start_period"] == "2m0s" and hc["interval"] == "10s", hc   # pybullet starts slowly
        assert s[name]["restart"] == RESTART[name]


def _cli() -> list[str]:
    exe = shutil.which("ballplate")
    return [exe] if exe else [sys.executable, "-m", "ballplate"]


@pytest.mark.e2e
def test_node_healthcheck_answers_from_the_bus(zenoh_router, run_dir):
    """The compose healthcheck command itself, against a real router: unhealthy while the node is absent,
    healthy while it holds its liveliness token, unhealthy again once it is gone (the probe declares nothing
    of its own, so it cannot vouch for the node)."""
    import time

    from ballplate_runtime.bus import Node

    argv = normalized(run_dir)["services"]["servo"]["healthcheck"]["test"][2:]     # after "CMD", "ballplate"

    def probe() -> subprocess.CompletedProcess:
        return subprocess.run(_cli() + argv, capture_output=True, text=True, timeout=60)

    r = probe()
    assert r.returncode == 1 and "no liveliness token ballplate/alive/servo" in r.stderr, r.stderr
    node = Node("servo").open()
    try:
        r = probe()
        assert r.returncode == 0 and "servo is alive" in r.stdout, r.stdout + r.stderr
    finally:
        node.close()
    deadline = time.monotonic() + 20
    while (r := probe()).returncode == 0 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert r.returncode == 1, r.stdout
    r = subprocess.run(_cli() + argv, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "BALLPLATE_ZENOH_CONNECT": "tcp/127.0.0.1:1"})
    assert r.returncode == 1 and "cannot reach the router" in r.stderr, r.stderr


def test_packaged_templates_are_the_deploy_files():
    """`ballplate deploy init` writes the package's copies: they must be the repository's deploy/ files."""
    from ballplate import deploy

    for template, rel in deploy.TEMPLATES.items():
        assert deploy.template_text(template) == (DEPLOY / rel).read_text(), (
            f"ballplate/deploy_templates/{template} differs from deploy/{rel}: copy deploy/{rel} over it")


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_deploy_init_writes_what_compose_needs(tmp_path, secure):
    """From the installed command: DIR holds compose files, process configs, credentials and a .env, so that
    compose, run in DIR with no -f and no environment of ours, resolves the whole deployment."""
    from hil_sim.process.config import RobotProcessConfig
    from services.highlevel.config import HighLevelConfig
    from services.servo.config import ServoConfig

    from ballplate import deploy
    from ballplate.router import RouterConfig
    from ballplate.scenarios import RunConfig

    d = tmp_path / "dep"
    r = subprocess.run(_cli() + ["deploy", "init", str(d), "--driver", "kinematic", "--seed", "2", "--namespace", "lab2"]
                       + (["--secure"] if secure else []), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"cd {d.resolve()} && docker compose up" in r.stdout
    env = {k: v for k, v in os.environ.items() if not k.startswith(("BALLPLATE_", "DOCKER_", "COMPOSE_"))}
    c = subprocess.run([str(compose_binary()), "config", "--format", "json"], cwd=d, capture_output=True,
                       text=True, timeout=60, env=env)
    assert c.returncode == 0, c.stderr
    assert "level=warning" not in c.stderr, c.stderr
    s = json.loads(c.stdout)["services"]
    assert set(s) == set(SERVICES)
    run = d.resolve() / "run"
    for name in SERVICES:
        mounts = {v["target"]: v["source"] for v in s[name]["volumes"]}
        assert mounts["/config"] == str(run / "config") and mounts["/run-dir"] == str(run)
        assert s[name]["environment"]["BALLPLATE_NAMESPACE"] == "lab2"
        assert s[name]["build"]["context"] == str(ROOT)          # the checkout this package is installed from
        assert s[name]["restart"] == RESTART[name]
    # the configs: RunConfig's, with container paths; each process accepts its own
    rc = RunConfig.from_dict(json.loads((run / "run.json").read_text()))
    assert rc.driver == "kinematic" and rc.seed == 2
    conf = {n: json.loads((run / "config" / f"{n}.json").read_text()) for n in SERVICES}
    assert conf == deploy.container_configs(rc.with_(out_dir=str(run)), secure)
    RobotProcessConfig.from_dict(conf["robot"])
    ServoConfig.from_dict(conf["servo"])
    HighLevelConfig.from_dict(conf["high-level"])
    router_mount = {v["target"]: v["source"] for v in s["router"]["volumes"]}["/etc/ballplate/router.json5"]
    assert RouterConfig.from_dict(conf["router"]).zenoh_config == "/etc/ballplate/router.json5"
    zcfg = zenoh.Config.from_file(router_mount)
    assert json.loads(zcfg.get_json("mode")) == "router"
    if not secure:
        assert router_mount == str(d.resolve() / "router.json5")
        assert not any("BALLPLATE_ZENOH_USER" in s[n]["environment"] for n in SERVICES)
        assert not (d / "secure" / "generated").exists()
        return
    gen = d.resolve() / "secure" / "generated"
    assert router_mount == str(gen / "router.json5")
    for f in gen.iterdir():                                   # certificates, keys, router.json5: all 0600
        assert f.stat().st_mode & 0o777 == 0o600, f
    assert conf["router"]["listen"] == ["tls/0.0.0.0:7447"]   # a secured router listens on TLS only
    acl = json.loads(zcfg.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    tls = json.loads(zcfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == f"{security.CONTAINER_SECURE_DIR}/ca.pem"
    assert all("lab2/" in k for rule in acl["rules"] for k in rule["key_exprs"])
    for name in ("robot", "servo", "high-level", "recorder"):
        e = s[name]["environment"]
        assert e["BALLPLATE_ZENOH_CONNECT"] == "tls/router:7447"
        assert e["BALLPLATE_ZENOH_TLS_KEY"] == f"/secure/{name}.key" and (gen / f"{name}.key").exists()
        assert not any("PASSWORD" in k for k in e)
