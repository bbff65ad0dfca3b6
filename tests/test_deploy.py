"""The deployment files (issue #5), checked with a real Docker Compose v2 implementation (compose-go's
static binary: ``config`` validates and normalizes a compose file without any engine)."""
from __future__ import annotations

import importlib.util
import json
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
SERVICES = ("router", "robot", "servo", "high-level")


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
        assert "build" not in svc                       # built beforehand (podman build / docker build)
        assert list(svc["networks"]) == ["bus"]
        assert svc["stop_signal"] == "SIGTERM" and svc["stop_grace_period"] == "15s"
        assert svc["restart"] == "no"
        mounts = {v["target"]: v for v in svc["volumes"]}
        assert mounts["/config"]["source"] == str(run_dir / "config") and mounts["/config"]["read_only"]
        assert mounts["/run-dir"]["source"] == str(run_dir) and not mounts["/run-dir"].get("read_only")
        assert svc["environment"]["BALLPLATE_NAMESPACE"] == "ballplate"
    assert cfg["networks"]["bus"]["driver"] == "bridge"
    assert cfg["name"] == "ballplate"


def test_services_find_the_router_by_name_and_wait_for_its_healthcheck(run_dir):
    s = normalized(run_dir)["services"]
    for name in ("robot", "servo", "high-level"):
        assert s[name]["environment"]["BALLPLATE_ZENOH_CONNECT"] == "tcp/router:7447"
        assert s[name]["depends_on"] == {"router": {"condition": "service_healthy", "required": True}}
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
    st = security.write_secure_config(tmp_path / "secure", dictionary_path=security.CONTAINER_DICTIONARY)
    s = normalized(run_dir, files=(COMPOSE_FILE, SECURE_FILE), env={"BALLPLATE_SECURE_DIR": str(st.directory)})["services"]
    mounts = {v["target"]: v["source"] for v in s["router"]["volumes"]}
    assert mounts["/etc/ballplate/router.json5"] == str(st.router_config_file)   # replaced, not added
    assert mounts[security.CONTAINER_DICTIONARY] == str(st.dictionary_file)
    acl = json.loads(zenoh.Config.from_file(str(st.router_config_file)).get_json("access_control"))
    subjects = {u for sub in acl["subjects"] for u in sub["usernames"]}
    for name in ("robot", "servo", "high-level"):
        env = s[name]["environment"]
        assert env["BALLPLATE_ZENOH_USER"] == name and name in subjects
        assert env["BALLPLATE_ZENOH_PASSWORD"] == st.passwords[name]
        assert env["BALLPLATE_ZENOH_CONNECT"] == "tcp/router:7447"
    assert "BALLPLATE_ZENOH_USER" not in s["router"]["environment"]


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
