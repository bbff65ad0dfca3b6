"""Packaging that tells the truth (issue #17): what pyproject promises is what installs and runs.

* requires-python and the classifiers say 3.11+ (rerun-sdk 0.41 needs 3.11; pybullet builds from source on 3.12+);
* the wheel carries the LICENSE, the deploy templates, the arm's URDF and ``python -m ballplate``;
* ``ballplate --version`` is the installed metadata's version;
* the core install (no ``sim``/``viz`` extra) runs the servo: it needs neither pybullet nor rerun nor matplotlib;
* one log format everywhere, and ``--log-level`` (else $BALLPLATE_LOG) reaches the services.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

from tests.test_launcher import fake  # noqa: F401  (the stand-in service fixture)

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
HEAVY = ("pybullet", "pybullet_data", "rerun", "matplotlib", "pinocchio")   # what the sim, viz, kinematics
                                                                            # extras bring


def _names(reqs: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in reqs}


def _cli() -> list[str]:
    exe = shutil.which("ballplate")
    return [exe] if exe else [sys.executable, "-m", "ballplate"]


# ------------------------------------------------------------------ metadata
def test_requires_python_and_classifiers_agree():
    assert PROJECT["requires-python"] == ">=3.11"          # rerun-sdk 0.41 has no 3.10 wheel
    versions = {c.rsplit(":: ", 1)[1] for c in PROJECT["classifiers"]
                if re.fullmatch(r"Programming Language :: Python :: 3\.\d+", c)}
    assert versions == {"3.11", "3.12", "3.13"}
    assert sys.version_info >= (3, 11)


def test_extras_split_the_simulation_from_the_core():
    core, extras = _names(PROJECT["dependencies"]), PROJECT["optional-dependencies"]
    assert not core & {"pybullet", "rerun-sdk", "matplotlib"}
    assert _names(extras["sim"]) == {"pybullet"}
    assert _names(extras["viz"]) == {"rerun-sdk", "matplotlib", "mcap"}   # mcap: the runs' bus.mcap, replay
    # `make demo` / `make test` install '.[test]': that must still be the whole stack
    assert "ballplate[sim,viz]" in extras["test"] and "ballplate[sim,viz]" in extras["all"]
    assert "'.[test]'" in (ROOT / "Makefile").read_text()


def test_the_container_image_installs_core_sim_and_viz():
    """deploy/Dockerfile's dependency layer computes its requirements from pyproject: run that very command."""
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    cmd = re.search(r'python -c "(import tomllib;[^"]+)"', text).group(1)
    out = subprocess.run([sys.executable, "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    extras = PROJECT["optional-dependencies"]
    assert out.stdout.split() == PROJECT["dependencies"] + extras["sim"] + extras["viz"]


def test_license_and_urls():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "WITHOUT WARRANTY OF ANY KIND" in text
    assert PROJECT["license"] == "MIT" and PROJECT["license-files"] == ["LICENSE"]
    assert {"Homepage", "Source", "Issues", "Documentation"} <= set(PROJECT["urls"])


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(ROOT),
                        "-w", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("ballplate-*.whl")
    return whl


def test_the_wheel_carries_license_templates_urdf_and_main(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
        lic = next(n for n in names if n.endswith(".dist-info/licenses/LICENSE"))
        assert z.read(lic) == (ROOT / "LICENSE").read_bytes()
        for f in ("ballplate/__main__.py", "ballplate_common/data/kuka_iiwa.urdf",
                  "ballplate/deploy_templates/docker-compose.yml", "ballplate/deploy_templates/router.json5",
                  "ballplate/deploy_templates/docker-compose.secure.yml"):
            assert f in names, f
            assert z.read(f) == (ROOT / f).read_bytes()
    assert "Requires-Python: >=3.11" in meta and "License-Expression: MIT" in meta
    assert re.search(r"^Requires-Dist: pybullet>=[\d.]+; extra == \"sim\"$", meta, re.M)
    assert re.search(r"^Requires-Dist: rerun-sdk.*; extra == \"viz\"$", meta, re.M)
    assert not re.search(r"^Requires-Dist: (pybullet|rerun-sdk|matplotlib)[^;]*$", meta, re.M)
    assert "Classifier: Programming Language :: Python :: 3.13" in meta and "Project-URL: Source" in meta


def test_version_from_the_installed_metadata():
    v = metadata.version("ballplate")
    assert v == PROJECT["version"]
    for argv in (_cli(), [sys.executable, "-m", "ballplate"]):
        r = subprocess.run(argv + ["--version"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.strip() == f"ballplate {v}", (argv, r.stdout, r.stderr)
    r = subprocess.run([sys.executable, "-m", "ballplate", "keys", "--json"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and json.loads(r.stdout)          # python -m ballplate is the whole CLI


# ------------------------------------------------------------------ the core install runs the servo
def test_the_bundled_urdf_is_pybullet_datas():
    import pybullet_data

    ours = ROOT / "ballplate_common" / "data" / "kuka_iiwa.urdf"
    assert ours.read_bytes() == (Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf").read_bytes()
    assert "Redistribution and use in source and binary forms" in ours.read_text()   # its BSD licence travels


NO_SIM = """
import importlib.abc, sys
class NoSim(importlib.abc.MetaPathFinder):   # as if the sim and viz extras were not installed
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {heavy!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, NoSim())
{body}
"""


def test_without_the_extras_the_arm_model_is_the_bundled_urdf():
    body = ("from ballplate_common.station import DEFAULT_STATION as S\n"
            "m = S.arm_model()\n"
            "print(S.urdf); print(m.dof)\n"
            "print(sorted(k for k in sys.modules if k.split('.')[0] in {heavy!r}))")
    code = NO_SIM.format(heavy=set(HEAVY), body=body.format(heavy=set(HEAVY)))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    urdf, dof, loaded = r.stdout.strip().splitlines()
    assert urdf == str(ROOT / "ballplate_common" / "data" / "kuka_iiwa.urdf") and dof == "7" and loaded == "[]"


@pytest.mark.e2e
def test_the_servo_runs_without_pybullet_rerun_or_matplotlib(zenoh_router, tmp_path):
    """`ballplate service servo` in a process where the sim, viz and kinematics extras cannot be imported: it
    takes the arm the robot (here the rig) describes, registers with the clock, computes its IK with the numpy
    chain (no Pinocchio) and commands the joints, like the full install."""
    import numpy as np

    from ballplate_common import messages as m
    from ballplate_common.kinematics import ArmModel
    from services.servo.config import ServoConfig
    from tests.test_servo import DT, LockstepRig, plate_tilt

    cfg = tmp_path / "servo.json"
    cfg.write_text(json.dumps({"clock": "lockstep"}))
    body = ("from ballplate.cli import main\n"
            "try:\n    rc = main(sys.argv[1:])\n"
            "finally:\n    print('loaded:', sorted(k for k in sys.modules if k.split('.')[0] in %r), flush=True)\n"
            "sys.exit(rc)") % (set(HEAVY),)
    log = open(tmp_path / "servo.log", "w")
    proc = subprocess.Popen([sys.executable, "-c", NO_SIM.format(heavy=set(HEAVY), body=body),
                             "service", "servo", "--config", str(cfg)], stdout=log, stderr=subprocess.STDOUT)
    station = ServoConfig().station
    rig = LockstepRig(ArmModel(str(ROOT / "ballplate_common" / "data" / "kuka_iiwa.urdf"), station.ee_link,
                               station.tool))
    try:
        rig.master.wait_for(["servo"], timeout=60)
        for k in range(1, 101):                          # 0.5 s, a setpoint every 4th tick (50 Hz)
            t = k * DT
            rig.tick(t, m.PlateSetpoint(stamp=t, seq=k, roll=0.03, pitch=-0.02) if k % 4 == 0 else None)
        assert len(rig.commands) >= 90 and rig.master.dropped == []
        tilt, _ = plate_tilt(rig.arm, rig.q)
        assert np.allclose(tilt, (0.03, -0.02), atol=2e-3), tilt      # it really tilted the plate
    finally:
        rig.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        log.close()
    out = (tmp_path / "servo.log").read_text()
    assert proc.returncode == 0, out
    assert "Traceback" not in out and "loaded: []" in out, out
    assert "kinematics: numpy (pinocchio not usable" in out, out


def test_a_run_without_the_viz_extra_says_which_extra_in_one_line(tmp_path):
    body = "from ballplate.cli import main\nsys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", NO_SIM.format(heavy=set(HEAVY), body=body), "run", "--driver",
                        "kinematic", "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    assert r.stderr.count("\n") == 1 and "pip install 'ballplate[viz]'" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ logs
LINE = re.compile(r"^(\d{4}-\d\d-\d\d) (\d\d:\d\d:\d\d\.\d{3}) (\S+)\[(\d+)\] (DEBUG|INFO|WARNING|ERROR|CRITICAL) "
                  r"(\S+): (.*)$")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _router_log(tmp_path: Path, argv_before: list[str], argv_after: list[str], env: dict[str, str],
                expect: str | None = None) -> str:
    """Start `ballplate ... service router`, wait until it accepts connections (and, with ``expect``, until that
    text is in its output: on a loaded machine the start-up line can come well after the listen), stop it;
    its output."""
    import threading

    port = _free_port()
    cfg = tmp_path / f"router-{port}.json"
    cfg.write_text(json.dumps({"listen": [f"tcp/127.0.0.1:{port}"]}))
    e = {k: v for k, v in os.environ.items() if k != "BALLPLATE_LOG"}
    e.update(env)
    p = subprocess.Popen(_cli() + argv_before + ["service", "router", "--config", str(cfg)] + argv_after,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=e)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60      # bounds on a hang, not timing assertions
        while time.monotonic() < deadline and p.poll() is None:
            try:
                socket.create_connection(("127.0.0.1", port), 1).close()
                break
            except OSError:
                time.sleep(0.2)
        time.sleep(0.5)                # its start-up line is written right after the listen
        while expect is not None and time.monotonic() < deadline and p.poll() is None \
                and not any(expect in ln for ln in list(lines)):
            time.sleep(0.1)
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            reader.join(10)
            raise AssertionError("the router did not stop within 60 s of SIGTERM:\n" + "".join(lines)) from None
    finally:
        if p.poll() is None:
            p.kill()
    reader.join(10)
    out = "".join(lines)
    assert p.returncode == 0, out
    return out


def test_one_log_format_and_the_log_level_option(tmp_path):
    default = _router_log(tmp_path, [], [], {}, expect="router listening on")
    lines = [ln for ln in default.splitlines() if ln.strip()]
    assert lines and all(LINE.match(ln) for ln in lines), default
    first = LINE.match(lines[0])
    assert first.group(3) == "router" and first.group(5) == "INFO" and "router listening on" in first.group(7)
    assert int(first.group(4)) > 0
    # WARNING silences the INFO lines: given before the command, after it, or by $BALLPLATE_LOG
    for before, after, env in ((["--log-level", "WARNING"], [], {}), ([], ["--log-level", "warning"], {}),
                               ([], [], {"BALLPLATE_LOG": "WARNING"}),
                               (["--log-level", "INFO"], ["--log-level", "WARNING"], {"BALLPLATE_LOG": "DEBUG"})):
        out = _router_log(tmp_path, before, after, env)
        assert "router listening on" not in out, (before, after, env, out)
    # the option wins over the environment
    assert "router listening on" in _router_log(tmp_path, ["--log-level", "INFO"], [], {"BALLPLATE_LOG": "ERROR"},
                                                 expect="router listening on")


def test_a_bad_log_level_in_the_environment_is_one_line():
    r = subprocess.run(_cli() + ["keys"], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "BALLPLATE_LOG": "loud"})
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "BALLPLATE_LOG=LOUD is not a log level" in r.stderr


def test_log_format_escapes_the_process_name():
    import logging

    from ballplate_runtime.logs import log_formatter

    rec = logging.LogRecord("ballplate.x", logging.WARNING, __file__, 1, "100%% sure: %s", ("yes",), None)
    m = LINE.match(log_formatter("a%b").format(rec))
    assert m and m.group(3) == "a%b" and m.group(6) == "ballplate.x" and m.group(7) == "100% sure: yes"


@pytest.mark.e2e
@pytest.mark.parametrize("level", ["INFO", "WARNING"])
def test_the_launcher_log_has_the_services_format(fake, tmp_path, monkeypatch, level):
    """A launcher run (stand-in children, as in test_launcher): launcher.log in the one format, at the level
    $BALLPLATE_LOG gives (what `ballplate --log-level` sets)."""
    import io

    from ballplate.launcher import Launcher
    from ballplate.scenarios import RunConfig
    from tests.test_launcher import Q_TEST1, fake_children

    monkeypatch.setenv("BALLPLATE_LOG", level)
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    Launcher(cfg, progress=io.StringIO(), tty=False, children=fake_children(
        fake, run_dir, high_level={"done_after_statuses": 40}, robot={"reach_at": 0.5, "goal_q": Q_TEST1})).run()
    lines = (run_dir / "logs" / "launcher.log").read_text().splitlines()
    parsed = [LINE.match(ln) for ln in lines]
    assert all(parsed), [ln for ln, m in zip(lines, parsed) if not m][:5]
    assert {m.group(3) for m in parsed} <= {"launcher"}
    listening = any("router listening on" in m.group(7) for m in parsed)     # an INFO line
    assert listening == (level == "INFO"), lines
