"""Every entry point of the installed ``ballplate`` command refuses bad arguments the same way: exit status 2,
exactly one line on stderr that says what is wrong, no traceback, nothing started.

Each case runs the real console script in a subprocess (about half a second each: argument errors are raised
before any heavy import or process start).
"""
from __future__ import annotations

import json
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from ballplate.cli import COMMANDS
from tests.support import ballplate as ballplate_cmd

# The module fixture runs every case (~0.5 s of CPU each, ~160 cases) before the first test: at a load
# average of 30 that outlasts the suite's 900 s per-test guard, which is meant for hangs, not for load.
pytestmark = pytest.mark.timeout(3600)

ROT = "1,0,0,0,1,0,0,0,1"
PLAN = ["plan", "--start", "0,0", "--goal", "0.05,0", "--goal-rotation", ROT]
SIM = ["sim", "--hold-tilt", "0.01,0", "--duration", "1"]


def _files(d: Path) -> dict[str, Path]:
    """Config files for the ``service`` cases, and a file / a non-empty directory where a directory or a new
    file is expected."""
    files = {
        "unknown_key": {"no_such_key": 1},
        "list": [1, 2],
        "robot_period": {"period": -1.0},
        "servo_rate": {"rate_hz": -5.0},
        "highlevel_coast": {"coast_limit": 0.0},
        "router_listen": {"listen": ["nope"]},
        "robot_driver": {"driver": "mujoco"},
        "servo_type": {"max_tilt": "ten degrees"},
    }
    out = {}
    for name, data in files.items():
        p = d / f"{name}.json"
        p.write_text(json.dumps(data))
        out[name] = p
    out["not_json"] = d / "not_json.json"
    out["not_json"].write_text("{ this is not json")
    out["a_file"] = d / "a_file.txt"
    out["a_file"].write_text("x\n")
    out["nonempty"] = d / "nonempty"
    out["nonempty"].mkdir()
    (out["nonempty"] / "x").write_text("x\n")
    return out


# (argv with {placeholders} for _files, a word the error line must contain)
CASES: list[tuple[list[str], str]] = [
    # the command itself
    ([], "required: COMMAND"),
    (["nosuchcommand"], "invalid choice"),
    # plan
    ([*PLAN, "--bogus"], "unrecognized arguments"),
    (["plan", "--start", "x,0", "--goal", "0.05,0", "--goal-rotation", ROT], "not a number"),
    (["plan", "--start", "nan,0", "--goal", "0.05,0", "--goal-rotation", ROT], "finite"),
    (["plan", "--start", "0.5,0", "--goal", "0.05,0", "--goal-rotation", ROT], "off the plate"),
    (["plan", "--start", "0,0", "--goal", "0.05,0", "--goal-rotation", "1,0,0"], "9 comma-separated"),
    (["plan", "--start", "0,0", "--goal", "0.05,0", "--goal-rotation", "2,0,0,0,1,0,0,0,1"], "not a rotation"),
    (["plan", "--start", "0,0", "--goal", "0.05,0"], "required: --goal-rotation"),
    ([*PLAN, "--mode", "fastest"], "invalid choice"),
    # analyze
    (["analyze"], "required: ANALYSIS"),
    (["analyze", "nope"], "invalid choice"),
    (["analyze", "controllability", "--bogus"], "unrecognized arguments"),
    # sim
    ([*SIM, "--out", "{d}/s1", "--bogus"], "unrecognized arguments"),
    (["sim", "--hold-tilt", "0.01,0", "--duration", "abc", "--out", "{d}/s1"], "invalid float"),
    (["sim", "--hold-tilt", "0.01,0", "--duration", "-1", "--out", "{d}/s1"], "--duration"),
    (["sim", "--hold-tilt", "0.01,0", "--duration", "nan", "--out", "{d}/s1"], "--duration"),
    (["sim", "--hold-tilt", "0.5,0", "--duration", "1", "--out", "{d}/s1"], "beyond 10 deg"),
    (["sim", "--hold-tilt", "a", "--duration", "1", "--out", "{d}/s1"], "two numbers"),
    ([*SIM, "--out", "{d}/s1", "--ball-start", "1,1"], "--ball-start"),
    ([*SIM, "--out", "{d}/s1", "--seed", "-3"], "--seed"),
    ([*SIM, "--out", "{a_file}"], "not a directory"),
    ([*SIM, "--out", "{d}/s1", "--driver", "mujoco"], "invalid choice"),
    (["sim", "--duration", "1", "--out", "{d}/s1"], "required: --hold-tilt"),
    # run
    (["run", "--bogus"], "unrecognized arguments"),
    (["run", "--duration", "abc"], "invalid float"),
    (["run", "--duration", "inf"], "positive"),
    (["run", "--duration", "0"], "positive"),
    (["run", "--seed", "-1"], "--seed"),
    (["run", "--seed", "1e3"], "invalid int"),
    (["run", "--driver", "mujoco"], "unknown driver 'mujoco'"),
    (["run", "--driver", "no_such_module:Driver"], "cannot load"),
    (["run", "--driver", "ballplate.scenarios:RunConfig"], "is not a RobotDriver"),
    (["run", "--driver", "franka"], "needs --robot-address"),
    (["run", "--driver", "franka", "--robot-address", "franka-sim", "--clock", "lockstep"], "--clock realtime"),
    (["run", "--driver", "franka", "--robot-address", "172.16.0.2:8080"], "port 1337 only"),
    (["run", "--driver", "franka", "--robot-address", "a b"], "is not HOST"),
    (["run", "--robot-address", "172.16.0.2"], "is for --driver franka"),
    (["run", "--realtime-priority", "50"], "is for realtime runs"),
    (["run", "--clock", "realtime", "--realtime-priority", "90"], "must be 0 (off) to 79"),
    (["run", "--start", "9,9"], "off the plate"),
    (["run", "--start", "abc"], "two numbers"),
    (["run", "--goal-rotation", "1,0,0,0,1,0,0,0,-1"], "not a rotation"),
    (["run", "--controller", "lqr"], "invalid choice"),
    (["run", "--fault", "Bad Spec"], "KIND"),
    (["run", "--fault", "nope@1"], "unknown kind"),
    (["run", "--fault", "kill:servo"], "needs a time"),
    (["run", "--fault", "kill:robot@1"], "not possible"),
    (["run", "--fault", "kill:nobody@1"], "unknown target"),
    (["run", "--fault", "stall@1+0"], "duration must be > 0"),
    (["run", "--fault", "vision-blackout@4"], "needs a duration"),
    (["run", "--fault", "vision-blackout@1e400+1"], "finite"),
    (["run", "--fault", "restart:servo@3:foo=1"], "unknown parameter"),
    (["run", "--fault", "kill:servo@3", "--fault", "restart:servo@4"], "already killed"),
    (["run", "--out", "{a_file}"], "not an empty directory"),
    (["run", "--out", "{nonempty}"], "not an empty directory"),
    (["run", "--perturb", "camera.rig_offset_mm"], "expected KEY=VALUE"),
    (["run", "--perturb", "camera.nope=1"], "unknown realism key"),
    (["run", "--perturb", "camera.rig_offset_mm=2deg"], "unit 'deg'"),
    (["run", "--perturb", "image.contrast=3"], "outside"),
    (["run", "--perturb", "ball.rolling_friction=1mm"], "unit 'mm'"),
    (["run", "--perturb", "robot.joint_lag_ms=-5"], "outside"),
    (["realism", "--json", "extra"], "unrecognized arguments"),
    (["run", "--realism", "kind"], "unknown realism profile"),
    (["run", "--config", "{d}/missing.toml"], "no such file"),
    (["run", "--config", "{not_json}"], "not TOML"),
    (["run", "--calibrate", "--calibration", "{d}/c.json"], "exclude each other"),
    (["run", "--calibrate", "--driver", "ballplate.scenarios:RunConfig"], "needs a simulated driver"),
    # realism
    (["realism", "--bogus"], "unrecognized arguments"),
    # schema
    (["schema", "nope"], "invalid choice"),
    # calibrate
    (["calibrate"], "required: --out"),
    (["calibrate", "--out", "{d}/c.json", "--views", "3"], "--views must be >= 8"),
    (["calibrate", "--out", "{d}/c.json", "--perturb", "camera.nope=1"], "unknown realism key"),
    (["calibrate", "--out", "{d}"], "is a directory"),
    (["calibrate", "--out", "{d}/no/such/c.json"], "does not exist"),
    # up (always realtime, no --clock; --duration ends it by itself)
    (["up", "--bogus"], "unrecognized arguments"),
    (["up", "--clock", "lockstep"], "unrecognized arguments"),
    (["up", "--duration", "0"], "positive"),
    (["up", "--status-every", "0"], "--status-every"),
    (["up", "--duration", "abc"], "invalid float"),
    (["up", "--duration", "5", "--out", "{nonempty}"], "not an empty directory"),
    # --log-level, before or after any command
    (["--log-level", "loud", "keys"], "invalid choice"),
    (["keys", "--log-level", "loud"], "invalid choice"),
    (["analyze", "controllability", "--log-level"], "expected one argument"),
    # deploy
    (["deploy"], "required: ACTION"),
    (["deploy", "bogus"], "invalid choice"),
    (["deploy", "init"], "required: DIR"),
    (["deploy", "init", "{nonempty}"], "not an empty directory"),
    (["deploy", "init", "{a_file}"], "not an empty directory"),
    (["deploy", "init", "{d}/dep1", "--scenario", "regulation"], "fixed duration"),
    (["deploy", "init", "{d}/dep1", "--driver", "mujoco"], "unknown driver"),
    (["deploy", "init", "{d}/dep1", "--source", "{d}"], "no deploy/Dockerfile"),
    (["deploy", "init", "{d}/dep1", "--namespace", "a/b"], "--namespace"),
    (["deploy", "init", "{d}/dep1", "--seed", "x"], "invalid int"),
    (["deploy", "health"], "required: NAME"),
    (["deploy", "health", "a*b"], "not a node name"),
    (["deploy", "health", "servo", "--timeout", "0"], "--timeout"),
    # secure
    (["secure"], "required: ACTION"),
    (["secure", "init"], "required: DIR"),
    (["secure", "init", "{a_file}"], "not a directory"),
    (["secure", "init", "{d}/sec1", "--listen", "tcp/0.0.0.0:7447"], "TLS endpoint"),
    (["secure", "init", "{d}/sec1", "--namespace", "a/b"], "--namespace"),
    (["up", "--seed", "x"], "invalid int"),
    (["up", "--start", "1,1"], "off the plate"),
    (["up", "--fault", "restart:robot@1"], "not possible"),
    # demo
    (["demo", "--bogus"], "unrecognized arguments"),
    (["demo", "--driver", "mujoco"], "invalid choice"),
    (["demo", "--out", "{a_file}"], "not an empty directory"),
    # service
    (["service"], "required"),
    (["service", "nope", "--config", "{unknown_key}"], "unknown service"),
    (["service", "servo", "--config", "{d}/missing.json"], "not found"),
    (["service", "servo", "--config", "{not_json}"], "not a JSON file"),
    (["service", "servo", "--config", "{list}"], "expected a JSON object"),
    (["service", "high-level", "--config", "{list}"], "expected a JSON object"),
    (["service", "router", "--config", "{list}"], "expected a JSON object"),
    (["service", "robot", "--config", "{unknown_key}"], "unknown key"),
    (["service", "servo", "--config", "{unknown_key}"], "unknown key"),
    (["service", "high-level", "--config", "{unknown_key}"], "unknown key"),
    (["service", "robot", "--config", "{robot_period}"], "period"),
    (["service", "robot", "--config", "{robot_driver}"], "mujoco"),
    (["service", "servo", "--config", "{servo_rate}"], "rate_hz"),
    (["service", "servo", "--config", "{servo_type}"], "max_tilt"),
    (["service", "high-level", "--config", "{highlevel_coast}"], "coast_limit"),
    (["service", "router", "--config", "{router_listen}"], "listen"),
    (["service", "recorder", "--config", "{unknown_key}"], "unknown key"),
    (["service", "recorder", "--config", "{list}"], "expected a JSON object"),
    # keys
    (["keys", "--bogus"], "unrecognized arguments"),
    (["keys", "--namespace"], "expected one argument"),
    (["keys", "--namespace", "a*b"], "not a key expression"),
    (["keys", "--namespace", "lab/"], "not a key expression"),
    # status
    (["status", "--bogus"], "unrecognized arguments"),
    (["status", "--timeout", "0"], "--timeout"),
    (["status", "--connect", "nowhere"], "--connect"),
    # view
    (["view"], "RUN_DIR"),
    (["view", "{d}/no/such/run"], "no such run directory"),
    (["view", "{a_file}"], "not a run directory"),
    (["view", "{d}"], "no recording.rrd"),
    # replay
    (["replay"], "RUN_DIR"),
    (["replay", "{d}/no/such/run"], "no such run directory"),
    (["replay", "{a_file}"], "not a run directory"),
    (["replay", "{d}"], "no bus.mcap"),
    (["replay", "{d}", "--node", "robot"], "invalid choice"),
    (["replay", "{d}", "--param", "gains.kp"], "KEY=VALUE"),
    # bench
    (["bench", "--bogus"], "unrecognized arguments"),
    (["bench", "--out", "{d}"], "is a directory"),
    (["bench", "--out", "{d}/no/such/dir/x.json"], "does not exist"),
    (["bench", "--runs", "{a_file}"], "not a directory"),
    (["bench", "--runs", "{nonempty}"], "not empty"),
    # campaign (nothing starts: Ray is only reached after every argument is checked)
    (["campaign", "--out", "{d}/c1"], "required: --trials"),
    (["campaign", "--trials", "0", "--out", "{d}/c1"], "--trials must be >= 1"),
    (["campaign", "--trials", "2", "--out", "{d}/c1", "--realism", "kind"], "unknown realism profile"),
    (["campaign", "--trials", "2", "--out", "{d}/c1", "--perturb", "camera.nope=1"], "unknown realism key"),
    (["campaign", "--trials", "2", "--out", "{nonempty}"], "not empty"),
    (["campaign", "--trials", "2", "--out", "{d}/c1", "--resume"], "no campaign.json"),
    (["campaign", "--trials", "2", "--out", "{d}/c1", "--ray-address", "127.0.0.1:1"], "cannot reach it"),
    (["campaign", "--trials", "2", "--out", "{d}/c1", "--ray-address", "nowhere"], "HOST:PORT"),
]


def test_every_command_has_cases():
    covered = {argv[0] for argv, _ in CASES if argv and argv[0] in COMMANDS}
    assert covered == set(COMMANDS)


def _exe() -> list[str]:
    return ballplate_cmd()


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict[int, dict]:
    """Every case run once, three at a time (each ~0.5 s of CPU, mostly imports), each in its own empty
    working directory; the shared fixture directory is listed before and after all of them."""
    d = tmp_path_factory.mktemp("cli")
    files = {k: str(v) for k, v in _files(d).items()}
    files["d"] = str(d)
    before = sorted(p.name for p in d.iterdir())

    def one(i: int) -> dict:
        argv = [a.format(**files) for a in CASES[i][0]]
        cwd = tmp_path_factory.mktemp(f"cwd{i}")
        res = subprocess.run([*_exe(), *argv], capture_output=True, text=True, timeout=300, cwd=cwd,
                             stdin=subprocess.DEVNULL)
        return {"argv": argv, "code": res.returncode, "stdout": res.stdout, "stderr": res.stderr,
                "left": [p.name for p in cwd.iterdir()]}

    with ThreadPoolExecutor(max_workers=3) as pool:
        out = dict(zip(range(len(CASES)), pool.map(one, range(len(CASES)))))
    out[-1] = {"before": before, "after": sorted(p.name for p in d.iterdir())}
    return out


@pytest.mark.parametrize("i", range(len(CASES)), ids=[" ".join(a)[:70] or "(none)" for a, _ in CASES])
def test_bad_arguments_exit_2_with_one_line(i, results):
    r, word = results[i], CASES[i][1]
    err = r["stderr"]
    assert r["code"] == 2, f"{r['argv']}: exit {r['code']}\nstdout: {r['stdout']}\nstderr: {err}"
    lines = err.strip("\n").splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0], err
    assert word in lines[0], lines[0]
    assert r["stdout"] == "", r["stdout"]
    assert r["left"] == []          # nothing was started or written: no run directory in the working directory


def test_nothing_was_written_next_to_the_fixtures(results):
    assert results[-1]["after"] == results[-1]["before"]
