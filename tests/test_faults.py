"""Fault injection (``ballplate run --fault SPEC``, :mod:`ballplate.lab.faults`) and records that survive a SIGTERM.

The first tests are unit tests (grammar, validation, the robot's image blackout, the outcome measures). The
``e2e`` ones run the real stack through the ``ballplate`` command, one run per fault shared by several tests
(module-scoped fixtures), lockstep unless said otherwise, and assert in simulated time from the records
(ground_truth.csv, estimates.csv, report.json, logs) -- never on wall-clock deadlines. The high-level kill and
restart run with the pybullet driver (the arm's dynamics level the plate; the ball is re-acquired in the
physics simulation), the others with the kinematic one for speed (``BALLPLATE_FAULT_DRIVER`` overrides all).
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from ballplate.lab import faults
from ballplate.report import GROUND_TRUTH_COLUMNS, read_csv
from ballplate.scenarios import FaultSpec, ScenarioError
from ballplate_common import messages as m
from hil_sim.driver import ConfigError
from hil_sim.process.config import RobotProcessConfig
from hil_sim.process.io import LoopIO
from hil_sim.process.loop import RobotLoop
from tests.support import rerun

DRIVER = os.environ.get("BALLPLATE_FAULT_DRIVER")
PERIOD = 0.005


# ------------------------------------------------------------------------------------------- unit
def test_fault_grammar_with_target_and_duration():
    f = FaultSpec.parse("kill:high-level@5")
    assert (f.kind, f.target, f.at, f.duration) == ("kill", "high-level", 5.0, None)
    f = FaultSpec.parse("vision-blackout@4+0.5")
    assert (f.kind, f.target, f.at, f.duration) == ("vision-blackout", None, 4.0, 0.5)
    f = FaultSpec.parse("stall:robot@4.25+1:observe=2")
    assert (f.target, f.at, f.duration, f.params) == ("robot", 4.25, 1.0, {"observe": 2.0})
    f = FaultSpec.parse("drop-images:rate=0.1")                   # the old KIND[:params] form still parses
    assert f.target is None and f.params == {"rate": 0.1}
    for bad, why in (("kill:nobody@1", "unknown target"), ("stall@1+0", "duration must be > 0"),
                     ("stall@1+x", "not a number"), ("kill@-2", ">= 0"), ("kill@inf", "finite")):
        with pytest.raises(ScenarioError, match=why):
            FaultSpec.parse(bad)


@pytest.mark.parametrize("spec, why", [
    ("nope@1", "unknown kind"),
    ("kill:servo", "needs a time"),
    ("kill@3", "target (none) not possible"),
    ("kill:robot@3", "not possible"),
    ("restart:robot@3", "not possible"),
    ("vision-blackout:servo@3+1", "not possible"),
    ("vision-blackout@3", "needs a duration"),
    ("kill:servo@3+1", "takes no duration"),
    ("restart:high-level@3:wait=x", "must be a number"),
    ("kill:servo@3:after=1", "unknown parameter"),
])
def test_faults_that_cannot_be_injected_are_refused(spec, why):
    with pytest.raises(ScenarioError, match=re.escape(why)):
        faults.check_faults([FaultSpec.parse(spec)])


def test_a_killed_process_cannot_be_killed_again():
    with pytest.raises(ScenarioError, match="already killed"):
        faults.check_faults([FaultSpec.parse("kill:servo@3"), FaultSpec.parse("restart:servo@4")])
    faults.check_faults([FaultSpec.parse("restart:servo@3"), FaultSpec.parse("kill:servo@4"),
                         FaultSpec.parse("stall@1+1"), FaultSpec.parse("vision-blackout@2+0.5")])


def test_the_launcher_gives_the_robot_its_blackout_schedule(tmp_path):
    over = faults.launcher_overrides([FaultSpec.parse("vision-blackout@4+0.5"), FaultSpec.parse("kill:servo@2")],
                                     tmp_path)
    assert over["robot"]["image_blackouts"] == [[4.0, 4.5]]
    assert {n: o["stats_file"] for n, o in over.items()} == {
        n: str(tmp_path / "stats" / f"{n}.json") for n in ("robot", "servo", "high-level")}
    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", **over["robot"]})
    assert cfg.image_blackouts == [(4.0, 4.5)]
    with pytest.raises(ConfigError, match="image_blackouts"):
        RobotProcessConfig.from_dict({"driver": "kinematic", "image_blackouts": [[2.0, 1.0]]})


def test_the_robot_publishes_no_images_during_a_blackout():
    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "duration": 1.2, "hold_tilt": [0.0, 0.0],
                                        "image_blackouts": [[0.4, 0.8]]})
    stamps: list[float] = []

    class IO(LoopIO):
        def images(self, msg: m.StereoImagePair) -> None:
            stamps.append(msg.stamp)

    loop = RobotLoop(cfg.make_driver(), cfg, IO())
    assert loop.run() == 0
    s = np.array(stamps)
    assert not np.any((s >= 0.4 - 1e-9) & (s < 0.8 - 1e-9))             # none in [0.4, 0.8)
    assert np.any(np.isclose(s, 0.38)) and np.any(np.isclose(s, 0.8))     # 50 Hz right up to it and from its end
    assert np.allclose(np.diff(s[s < 0.39]), 0.02) and np.allclose(np.diff(s[s >= 0.8]), 0.02)
    (w,) = loop.blackouts.summary()
    assert w["withheld"] == 20 and math.isclose(w["first_withheld"], 0.4) and math.isclose(w["last_withheld"], 0.78)


def test_plate_settling_measure():
    t = np.arange(0, 2.0, PERIOD)
    roll = np.where(t < 0.3, 0.02 * (1 - t / 0.3), 0.0)          # levels in 0.3 s, then still
    pitch = np.zeros_like(t)
    s = faults.plate_settling(t, roll, pitch, t0=0.0)
    assert s["tilt_at_fault"] == pytest.approx(0.02)
    assert 0.2 < s["level_and_still_after"] <= 0.3 + PERIOD       # level (< 2 mrad) before 0.3, still from 0.3
    roll2 = roll.copy()
    shake = (t > 1.5) & (t < 1.7)
    roll2[shake] = 0.001 * np.sin(200 * t[shake])                 # level but shaking: not still
    assert faults.plate_settling(t, roll2, pitch, t0=0.0)["level_and_still_at"] >= 1.7 - PERIOD
    roll3 = np.where(t > 1.0, 0.003, roll)                         # tilted again: never for good
    assert faults.plate_settling(t, roll3, pitch, t0=0.0)["level_and_still_at"] is None


# ------------------------------------------------------------------------------------------- e2e helpers
def run_stack(tmp: Path, *args: str, driver: str = "kinematic", timeout: float = 900) -> dict:
    run_dir = tmp / "run"
    res = subprocess.run([sys.executable, "-m", "ballplate.cli", "run", "--scenario", "paper-test-1",
                          "--driver", DRIVER or driver, "--out", str(run_dir), *args],
                         capture_output=True, text=True, timeout=timeout)
    rep = json.loads((run_dir / "report.json").read_text())
    return {"code": res.returncode, "stdout": res.stdout, "stderr": res.stderr, "run_dir": run_dir, "report": rep,
            "gt": read_csv(run_dir / "ground_truth.csv", GROUND_TRUTH_COLUMNS),
            "est": read_csv(run_dir / "estimates.csv", ("t",)) if (run_dir / "estimates.csv").exists() else None}


def log(run: dict, name: str) -> str:
    return (run["run_dir"] / "logs" / f"{name}.log").read_text(errors="replace")


def fault(run: dict, i: int = 0) -> dict:
    return run["report"]["faults"][i]


def tilt(gt: dict) -> np.ndarray:
    return np.maximum(np.abs(gt["plate_roll"]), np.abs(gt["plate_pitch"]))


# ------------------------------------------------------------------------------------------- kill:high-level
T_KILL = 4.0


@pytest.fixture(scope="module")
def killed_high_level(tmp_path_factory):
    return run_stack(tmp_path_factory.mktemp("kill_hl"), "--fault", f"kill:high-level@{T_KILL:g}", driver="pybullet")


@pytest.mark.e2e
def test_high_level_kill_is_injected_at_its_simulated_time(killed_high_level):
    run = killed_high_level
    rep = run["report"]
    f = fault(run)
    assert f["injected"] and f["t_injected"] == pytest.approx(T_KILL, abs=1e-9)   # exactly the tick at T
    assert [e["event"] for e in f["events"]] == ["SIGKILL"] and f["events"][0]["returncode"] == -9
    assert rep["processes"]["high-level"]["returncode"] == -9
    assert rep["processes"]["robot"]["returncode"] == 0 and rep["processes"]["servo"]["returncode"] == 0
    est = run["est"]
    assert est["t"].max() <= T_KILL + 1e-9                         # the high level did nothing after T
    assert "participant high-level disappeared at t=4.000" in log(run, "robot")


@pytest.mark.e2e
def test_after_the_kill_the_servo_levels_the_plate_within_half_a_second(killed_high_level):
    run = killed_high_level
    gt = run["gt"]
    t, th = gt["t"], tilt(gt)
    at_kill = th[np.argmin(np.abs(t - T_KILL))]
    assert at_kill > 0.003                                          # it was tilted: the test means something
    after = t >= T_KILL + 0.5
    assert t[-1] >= T_KILL + 2.9                                     # and we watched for 3 s
    assert th[after].max() <= 0.002                                  # level within 2 mrad from T + 0.5 s on ...
    rate = np.maximum(np.abs(np.diff(gt["plate_roll"])), np.abs(np.diff(gt["plate_pitch"]))) / np.diff(t)
    assert rate[after[1:]].max() <= 0.01                             # ... and still (< 10 mrad/s) to the end
    trips = [e["t"] for e in run["report"]["events"] if e["kind"] == "watchdog"]
    assert trips and T_KILL < trips[0] <= T_KILL + 0.15             # the servo's watchdog (100 ms) did it
    assert "watchdog tripped" in log(run, "servo")


@pytest.mark.e2e
def test_the_report_says_what_the_kill_did(killed_high_level):
    run = killed_high_level
    rep = run["report"]
    assert run["code"] == 0 and rep["status"] == "safe-stop", rep["end_reason"]
    assert "kill:high-level@4" in rep["end_reason"] and rep["end_time"] == pytest.approx(T_KILL + 3.0)
    o = fault(run)["outcome"]
    assert o["ok"] is True and o["level_and_still_after"] <= 0.5
    assert o["tilt_at_fault"] > 0.003 and o["max_tilt_when_settled"] <= 0.002
    assert o["servo_watchdog_tripped_at"] > T_KILL
    assert "fault kill:high-level@4" in run["stdout"] and "plate level" in run["stdout"]


# ------------------------------------------------------------------------------------------- restart:high-level
T_RESTART = 4.0


@pytest.fixture(scope="module")
def restarted_high_level(tmp_path_factory):
    # the run's tolerances are this test's bounds (10 mm, 0.1 rad): exit 0 means it met them on ground truth
    return run_stack(tmp_path_factory.mktemp("restart_hl"), "--fault", f"restart:high-level@{T_RESTART:g}",
                     "--tolerance-mm", "10", "--tolerance-rad", "0.1", driver="pybullet")


@pytest.mark.e2e
def test_restarted_high_level_resumes_and_completes_test_1(restarted_high_level):
    run = restarted_high_level
    rep = run["report"]
    assert run["code"] == 0 and rep["status"] == "completed", rep["end_reason"]
    mt = rep["metrics"]
    assert mt["ball_on_plate"] is True
    assert mt["final_position_error"] <= 0.010
    assert mt["final_orientation_error"] <= 0.1
    assert mt["max_path_deviation"] <= 0.025


@pytest.mark.e2e
def test_the_restart_resumes_from_the_checkpoint_and_costs_little_simulated_time(restarted_high_level):
    run = restarted_high_level
    f = fault(run)
    ev = [e["event"] for e in f["events"]]
    assert ev[0] == "SIGKILL" and ev[1] == "started again" and ev[2].startswith("registered with the clock")
    killed_pid, new_pid = f["events"][0]["pid"], f["events"][1]["pid"]
    assert killed_pid != new_pid == run["report"]["processes"]["high-level"]["pid"]
    assert run["report"]["processes"]["high-level"]["returncode"] == 0
    text = log(run, "high-level")
    resumed = re.findall(r"resumed from checkpoint at t=([0-9.]+) in phase (\w+)", text)
    assert len(resumed) == 1 and T_RESTART - 1.0 <= float(resumed[0][0]) <= T_RESTART
    assert resumed[0][1] == "tracking"
    assert text.count("high level up") == 2
    # the clock waited for the new process: the frames go on with no gap in simulated time ...
    t = run["est"]["t"]
    near = t[(t > T_RESTART - 0.5) & (t < T_RESTART + 1.0)]
    assert np.diff(near).max() <= 0.03
    # ... and the ball is measured again within a few frames (re-acquired by Hough, the locks were lost)
    meas = run["est"]["meas_x"]
    first_meas = t[(t > T_RESTART) & np.isfinite(meas)].min()
    assert first_meas <= T_RESTART + 0.25
    o = f["outcome"]
    assert o["ok"] is True and o["simulated_time_lost"] <= 0.05 and o["resumed_in_phase"] == "tracking"
    # the servo never noticed: its watchdog (100 ms of simulated time) did not trip
    assert not [e for e in run["report"]["events"] if e["kind"] == "watchdog"]


# ------------------------------------------------------------------------------------------- kill:servo
T_SERVO = 4.0


@pytest.fixture(scope="module")
def killed_servo(tmp_path_factory):
    return run_stack(tmp_path_factory.mktemp("kill_servo"), "--fault", f"kill:servo@{T_SERVO:g}")


@pytest.mark.e2e
def test_after_a_servo_kill_the_robot_holds_its_joints(killed_servo):
    run = killed_servo
    gt = run["gt"]
    t = gt["t"]
    held = t >= T_SERVO + 0.1                 # the driver holds 50 ms after the last command
    assert held.sum() > 20
    for col in ("plate_roll", "plate_pitch"):
        assert np.ptp(gt[col][held]) <= 1e-3                       # the plate does not move any more
    assert re.search(r"no command for 0\.0[5-9]\d* s, holding", log(run, "robot"))
    assert "participant servo disappeared at t=4.000" in log(run, "robot")
    assert run["report"]["processes"]["servo"]["returncode"] == -9


@pytest.mark.e2e
def test_after_a_servo_kill_the_high_level_stops_commanding(killed_servo):
    run = killed_servo
    est = run["est"]
    t, phase = est["t"], est["phase"]
    stopped = t[(t >= T_SERVO) & (phase == "stopped")]
    assert len(stopped) and stopped.min() <= T_SERVO + 0.1         # it noticed alive/servo go
    after = t > stopped.min()
    assert not np.isfinite(est["roll"][after]).any()              # and published no setpoint after that
    phases = [e["detail"] for e in run["report"]["events"] if e["kind"] == "phase"]
    assert any(d.startswith("stopped: servo gone") for d in phases)
    o = fault(run)["outcome"]
    assert o["ok"] is True and o["setpoints_after_stop"] == 0 and o["plate_motion_while_held"] <= 1e-3
    rep = run["report"]
    # the plate is held where it was, tilted: the ball may roll off; the report says which happened
    if rep["metrics"]["ball_on_plate"]:
        assert rep["status"] == "safe-stop"
    else:
        assert rep["status"] == "failed" and "left the plate" in rep["end_reason"]
        assert o["ball_left_plate_at"] > T_SERVO


# ------------------------------------------------------------------------------------------- vision-blackout
T_BLACK, D_BLACK = 4.0, 1.0


@pytest.fixture(scope="module")
def blackout(tmp_path_factory):
    return run_stack(tmp_path_factory.mktemp("blackout"), "--fault", f"vision-blackout@{T_BLACK:g}+{D_BLACK:g}")


@pytest.mark.e2e
def test_no_images_during_the_blackout(blackout):
    run = blackout
    stats = json.loads((run["run_dir"] / "stats" / "robot.json").read_text())
    (w,) = stats["image_blackouts"]
    assert w["withheld"] == round(D_BLACK / 0.02)                  # 50 Hz frames, all of them withheld
    assert w["first_withheld"] == pytest.approx(T_BLACK) and w["last_withheld"] == pytest.approx(T_BLACK + 0.98)
    est = run["est"]
    t = est["t"]
    during = (t >= T_BLACK) & (t < T_BLACK + D_BLACK)
    assert during.sum() >= 45 and not np.isfinite(est["meas_x"][during]).any()
    assert np.isfinite(est["meas_x"][(t >= T_BLACK + D_BLACK) & (t < T_BLACK + D_BLACK + 0.2)]).any()


@pytest.mark.e2e
def test_the_high_level_coasts_for_a_bounded_time_then_stops_safely(blackout):
    run = blackout
    est = run["est"]
    t, phase = est["t"], est["phase"]
    coast = t[(t >= T_BLACK) & (phase == "coasting")]
    stop = t[(t >= T_BLACK) & (phase == "stopped")]
    assert len(coast) and coast.min() <= T_BLACK + 0.03            # coasting on the filter at once ...
    assert len(stop) and stop.min() <= T_BLACK + 0.25 + 0.03        # ... for at most the coast limit (0.25 s)
    assert not ((t > stop.min()) & (phase != "stopped")).any()      # a stopped maneuver is not resumed
    blind = (t > stop.min()) & (t < T_BLACK + D_BLACK)
    assert (est["roll"][blind] == 0).all() and (est["pitch"][blind] == 0).all()   # level while blind
    assert "holding it at" in log(run, "high-level")                 # then the ball, seen again, is held


@pytest.mark.e2e
def test_the_ball_stays_on_the_plate_through_the_blackout(blackout):
    run = blackout
    rep, gt = run["report"], run["gt"]
    assert run["code"] == 0 and rep["status"] == "safe-stop", rep["end_reason"]
    assert rep["metrics"]["ball_on_plate"] is True
    assert gt["t"][-1] >= T_BLACK + D_BLACK + 2.9                    # watched for 3 s after the blackout ...
    last = gt["t"] >= gt["t"][-1] - 0.5
    v = math.hypot(np.ptp(gt["x"][last]), np.ptp(gt["y"][last])) / 0.5
    assert v <= 0.01                                                 # ... by then held at rest, not rolling away
    o = fault(run)["outcome"]
    assert fault(run)["injected"] and o["ok"] is True and o["frames_withheld"] == 50


# ------------------------------------------------------------------------------------------- stall (realtime)
T_STALL, D_STALL = 3.0, 1.0


@pytest.fixture(scope="module")
def stalled(tmp_path_factory):
    return run_stack(tmp_path_factory.mktemp("stall"), "--clock", "realtime", "--duration", "12",
                     "--fault", f"stall:robot@{T_STALL:g}+{D_STALL:g}")


@pytest.mark.e2e
def test_a_stalled_robot_does_not_replay_the_missed_time_in_a_burst(stalled):
    run = stalled
    f = fault(run)
    assert f["injected"] and [e["event"] for e in f["events"]] == ["SIGSTOP", "SIGCONT"]
    assert f["events"][1]["stopped_wall_s"] >= D_STALL
    # the robot saw and logged this stall: a stall line, written within a second after the SIGCONT (wall clock
    # of the log lines, local time), at least as late as the stall was long (the machine stalls on its own too)
    cont = datetime.fromtimestamp(f["events"][1]["unix_time"])
    cont_s = cont.hour * 3600 + cont.minute * 60 + cont.second + cont.microsecond / 1e6
    lines = re.findall(r"^\d{4}-\d\d-\d\d (\d\d):(\d\d):(\d\d\.\d+) \S+ WARNING \S+ realtime: period \d+ started ([0-9.]+) ms late "
                       r"\(stall\)", log(run, "robot"), re.M)
    ours = [float(ms) for h, mi, sec, ms in lines
            if -0.05 <= (int(h) * 3600 + int(mi) * 60 + float(sec) - cont_s + 43200) % 86400 - 43200 <= 1.0]
    assert ours and max(ours) >= 0.95 * D_STALL * 1e3, lines
    o = f["outcome"]
    # in the wall second after the SIGCONT the launcher received about one ground truth per period, not the
    # missed second's 200 on top of it
    assert o["ground_truth_msgs_after_resume"] <= 1.5 * o["after_resume_wall_s"] / PERIOD + 10
    assert o["burst_after_resume"] is False and o["ok"] is True
    gt = run["gt"]
    after = gt["t"][gt["t"] >= f["t_injected"]]
    assert len(after) > 100 and np.diff(after).max() <= PERIOD + 1e-9   # the records keep a row per period


@pytest.mark.e2e
def test_after_the_stall_the_run_goes_on_or_stops_safely(stalled):
    """No process crashed; the high level noticed (no images: coasting, then stopped) and the run ended on its
    own. The simulated world lives through a stall of up to 1 s (hil_sim.robot_process): nothing controls the
    ball meanwhile, so a ball rolling towards an edge may leave the plate; then the report says so, after the
    stall and after the high level had stopped."""
    rep = stalled["report"]
    assert {n: p["returncode"] for n, p in rep["processes"].items()} == {"robot": 0, "servo": 0, "high-level": 0}
    assert all(p["stopped_with"] == "SIGTERM" for p in rep["processes"].values())
    f = fault(stalled)
    phases = [(e["t"], e["detail"]) for e in rep["events"] if e["kind"] == "phase"]
    if rep["status"] in ("completed", "safe-stop"):
        assert rep["metrics"]["ball_on_plate"] is True
    elif rep["end_reason"].startswith("duration cap of 12 s reached before done"):
        # neither done nor stopped within the cap: an honest failure (exit 1), with the ball still on the plate
        assert rep["status"] == "failed" and stalled["code"] == 1 and rep["metrics"]["ball_on_plate"] is True
    else:
        assert rep["status"] == "failed" and "left the plate" in rep["end_reason"], rep["end_reason"]
        off = rep["metrics"]["left_plate_at"]
        assert off > f["t_injected"]
        stops = [t for t, d in phases if d.startswith("stopped") and t is not None]
        assert stops and min(stops) <= off
    if any(t is not None and t <= f["t_injected"] and d.startswith(("tracking", "settling")) for t, d in phases):
        # it was controlling the ball when the robot froze: it coasted, then stopped for want of images
        assert any(d.startswith("stopped: vision lost") for t, d in phases if t is not None and t >= f["t_injected"])


# ------------------------------------------------------------------------------------------- SIGTERM
def verify_rrd(path: Path) -> None:
    res = subprocess.run([*rerun(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.e2e
def test_sigterm_to_the_launcher_mid_run_leaves_every_record_complete(tmp_path):
    run_dir = tmp_path / "run"
    err = tmp_path / "stderr.txt"
    with err.open("w") as ferr:
        proc = subprocess.Popen([sys.executable, "-m", "ballplate.cli", "run", "--scenario", "paper-test-1",
                                 "--driver", "kinematic", "--out", str(run_dir)], stdout=subprocess.DEVNULL,
                                stderr=ferr)
        try:
            deadline = time.monotonic() + 600
            while "tracking" not in err.read_text(errors="replace"):
                assert proc.poll() is None and time.monotonic() < deadline, err.read_text()
                time.sleep(0.1)
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert code == 130, err.read_text()
    assert "stopping (SIGTERM): completing the records" in err.read_text()
    rep = json.loads((run_dir / "report.json").read_text())          # complete JSON
    assert rep["status"] == "interrupted" and rep["end_reason"] == "SIGTERM"
    for name, p in rep["processes"].items():
        assert p["returncode"] == 0 and p["stopped_with"] == "SIGTERM", name      # each stopped cleanly
    text = (run_dir / "ground_truth.csv").read_text()
    lines = text.splitlines()
    assert text.endswith("\n") and lines[0] == ",".join(GROUND_TRUTH_COLUMNS)
    assert all(len(line.split(",")) == len(GROUND_TRUTH_COLUMNS) for line in lines)
    assert rep["metrics"]["samples"] == len(lines) - 1 > 100
    est = (run_dir / "estimates.csv").read_text()
    assert est.endswith("\n") and len({len(x.split(",")) for x in est.splitlines()}) == 1
    json.loads((run_dir / "plan.json").read_text())
    json.loads((run_dir / "checkpoint.json").read_text())
    for name in ("robot", "servo", "high-level"):                    # every process wrote its stats on the way out
        assert json.loads((run_dir / "stats" / f"{name}.json").read_text())["node"] == name
    verify_rrd(run_dir / "recording.rrd")
