"""``ballplate run --driver module:Class`` (issue #11): a known name or a path to a RobotDriver subclass of the
user's own, checked before any process starts (exit 2 and one line otherwise); a run with one uses it."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ballplate.scenarios import RunConfig, ScenarioError, check_driver

ROOT = Path(__file__).resolve().parents[1]
CUSTOM = "tests.custom_driver:TaggedKinematicDriver"


def test_a_known_name_or_a_driver_path_is_accepted_and_reaches_the_robot_config():
    assert check_driver("kinematic") == "kinematic"
    cfg = RunConfig.build("regulation", driver=CUSTOM)
    assert cfg.robot_config("/tmp/x")["driver"] == CUSTOM
    # what the robot process will do with it: load the class and build its config (no process started)
    from hil_sim.process.config import RobotProcessConfig

    from tests.custom_driver import TaggedKinematicDriver
    rp = RobotProcessConfig.from_dict(cfg.robot_config("/tmp/x"))
    assert type(rp.make_driver()) is TaggedKinematicDriver


@pytest.mark.parametrize("driver, why", [
    ("mujoco", "unknown driver 'mujoco'"),
    ("tests.no_such_module:Driver", "cannot load"),
    ("tests.custom_driver:Missing", "cannot load"),
    ("tests.custom_driver:NotADriver", "is not a RobotDriver"),
    ("hil_sim.simulated:SimulatedDriver", "is abstract"),
])
def test_a_driver_that_is_not_one_is_refused(driver, why):
    with pytest.raises(ScenarioError, match=why):
        RunConfig.build("regulation", driver=driver)


def _env() -> dict[str, str]:
    # the test helper module is importable by the run and by the processes it starts (they inherit this)
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}


def test_run_refuses_a_bad_driver_path_in_one_line_before_starting_anything(tmp_path):
    res = subprocess.run([sys.executable, "-m", "ballplate.cli", "run", "--driver", "tests.custom_driver:NotADriver",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, env=_env())
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not a RobotDriver" in lines[0] and "Traceback" not in res.stderr
    assert list(tmp_path.iterdir()) == []          # no run directory: nothing was started


@pytest.mark.e2e
def test_a_run_with_a_driver_of_ones_own_uses_it(tmp_path):
    """The whole stack (lockstep) for 1 s of the regulation scenario with the custom driver: the robot process
    loaded it by its path (its log line), stepped it (ground truth for the whole second) and the report names it."""
    pytest.importorskip("hil_sim.robot_process")
    run_dir = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "ballplate.cli", "run", "--scenario", "regulation", "--driver", CUSTOM,
                          "--duration", "1", "--out", str(run_dir)], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path, env=_env())
    assert res.returncode in (0, 1), res.stderr[-3000:]       # 1: the regulation's 10 s were capped at 1 s
    from tests.custom_driver import TAG
    assert TAG in (run_dir / "logs" / "robot.log").read_text()
    rows = (run_dir / "ground_truth.csv").read_text().strip().splitlines()[1:]
    assert float(rows[-1].split(",")[0]) >= 0.99
    rep = json.loads((run_dir / "report.json").read_text())
    assert CUSTOM in json.dumps(rep)
