"""The launcher: argument validation, start-up failures, the end of a run, Ctrl-C, the standalone router.

Most tests run the launcher against stand-in services (``FAKE``: real bus nodes in real processes that publish
what the robot and the high level publish); the last one runs the real stack and is skipped until it exists.
"""
from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ballplate import cli
from ballplate_runtime.bus import BusConfig, Node
from ballplate.launcher import ChildSpec, Launcher, Progress, summary_lines
from ballplate.scenarios import RunConfig
from tests.conftest import free_port
from tests.support import rerun

FAKE = textwrap.dedent('''
    """Stand-in service: behaves like the robot / high level / servo as far as the launcher can tell."""
    import json, sys, time
    from pathlib import Path
    from ballplate_runtime.bus import BusConfig, Node, stop_on_signals
    from ballplate_common import keys, messages as m

    role, cfg = sys.argv[1], json.loads(Path(sys.argv[2]).read_text())
    if cfg.get("fail"):
        print(f"{role}: failing on purpose: {cfg['fail']}", flush=True)
        sys.exit(3)
    stop = stop_on_signals()
    node = Node(role, BusConfig.from_env()).open()
    run_dir = Path(cfg["run_dir"])
    print(f"{role} up", flush=True)
    try:
        if role == "robot":
            gt, img = node.publisher(keys.GROUND_TRUTH), node.publisher(keys.STEREO_IMAGES)
            with (run_dir / "ground_truth.csv").open("w") as f:
                f.write("t,x,y,z,qw,qx,qy,qz,plate_roll,plate_pitch\\n")
                k = 0
                q = cfg.get("goal_q", [1, 0, 0, 0])        # the ball's orientation throughout
                while not stop.is_set():
                    t = k * 0.005
                    x = 0.08
                    y = -0.047 - (0.1 * t if cfg.get("roll_off") else 0.033 * min(t / cfg.get("reach_at", 2.0), 1.0))
                    f.write(f"{t},{x},{y},0.035,{q[0]},{q[1]},{q[2]},{q[3]},0.01,0.02\\n")
                    gt.put(m.GroundTruth(stamp=t, seq=k, position=[x, y, 0.035], quaternion=q,
                                         plate_roll=0.01, plate_pitch=0.02))
                    if k % 4 == 0:
                        img.put(m.StereoImagePair(stamp=t, seq=k, width=64, height=48,
                                                  left=bytes(64 * 48), right=bytes(64 * 48)))
                    k += 1
                    time.sleep(0.002)
        elif role == "high-level":
            st = node.publisher(keys.HIGHLEVEL_STATUS)
            life = node.publisher(keys.NODE_LIFECYCLE, node="high-level")
            (run_dir / "plan.json").write_text(json.dumps(
                {"start": [0.08, -0.047], "goal": [0.08, -0.08], "waypoints": [[0.08, -0.047], [0.08, -0.08]]}))
            k = 0
            while not stop.is_set():
                done = cfg.get("done_after_statuses") is not None and k >= cfg["done_after_statuses"]
                if cfg.get("die_after_statuses") is not None and k >= cfg["die_after_statuses"]:
                    sys.exit(3)
                if cfg.get("error_after_statuses") is not None and k == cfg["error_after_statuses"]:
                    life.put(m.LifecycleState(stamp=0.02 * k, node="high-level", state="error",
                                              detail=cfg["error_detail"]))
                st.put(m.HighLevelStatus(stamp=0.02 * k, seq=k, phase="done" if done else cfg.get("phase", "tracking"),
                                         segment=0, progress=0.5, reference=[0.08, -0.06], tracking_error=0.004,
                                         orientation_error=0.2, rejected=4, done=done, detail=cfg.get("detail", "")))
                k += 1
                time.sleep(0.02)
        else:
            while not stop.wait(0.1):
                pass
    finally:
        node.close()
        print(f"{role} stopped", flush=True)
''')


@pytest.fixture
def fake(tmp_path) -> Path:
    p = tmp_path / "fake_service.py"
    p.write_text(FAKE)
    return p


def fake_children(fake: Path, run_dir: Path, **per_role: dict) -> list[ChildSpec]:
    return [ChildSpec(role, {"run_dir": str(run_dir), **per_role.get(role.replace("-", "_"), {})},
                      argv=[sys.executable, str(fake), role, str(run_dir / "config" / f"{role}.json")])
            for role in ("robot", "servo", "high-level")]


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def verify_rrd(path: Path) -> None:
    proc = subprocess.run([*rerun(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# ------------------------------------------------------------------------------------------- arguments
OBLIQUE = ("0.0994281922265,0.900571807773,0.423183711447,0.900571807773,0.0994281922265,-0.423183711447,"
           "-0.423183711447,0.423183711447,-0.801143615547")    # 2.5 rad about (1, 1, 0) / sqrt(2)
@pytest.mark.parametrize("argv, message", [
    (["run", "--scenario", "custom", "--goal", "0,0"], "needs --start, --goal-rotation"),
    (["run", "--goal-rotation", "1,0,0,0,1,0,0,0,1.1"], "not a rotation"),
    (["run", "--goal-rotation", "1,0,0"], "nine numbers"),
    (["run", "--start", "0.3,0"], "off the plate"),
    (["run", "--start", "abc"], "two numbers"),
    (["run", "--duration", "0"], "positive"),
    (["run", "--scenario", "regulation", "--planner", "paper"], "does not plan"),
    (["run", "--fault", "Bad Spec"], "KIND[@T]"),
    (["run", "--scenario", "nope"], "invalid choice"),
    (["run", "--clock", "fast"], "invalid choice"),
    (["run", "--seed", "x"], "invalid int"),
    (["up", "--clock", "lockstep"], "unrecognized arguments"),
    (["demo", "--driver", "mujoco"], "invalid choice"),
    (["run", "--tolerance-mm", "0"], "--tolerance-mm must be a positive number"),
    (["run", "--tolerance-mm", "nan"], "--tolerance-mm must be a positive number"),
    (["run", "--tolerance-rad", "-0.1"], "--tolerance-rad must be a positive number"),
    (["run", "--tolerance-rad", "x"], "invalid float"),
    (["up", "--tolerance-mm", "5"], "unrecognized arguments"),       # up runs until a signal: nothing to judge
    # the paper plan of an oblique 2.5 rad goal rotation leaves the workspace: refused before anything starts
    (["run", "--scenario", "custom", "--start", "0.05,0.05", "--goal", "-0.05,-0.05", "--goal-rotation", OBLIQUE,
      "--planner", "paper"], "the plan leaves the workspace at waypoint 3 of 4, (-0.2441, 0.0533) m, outside "
                             "|x|, |y| <= 0.165 m"),
])
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        code = cli.main(argv)
    except SystemExit as exc:            # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert message in err
    assert not (tmp_path / "runs").exists()   # nothing was started


def test_an_old_run_directory_is_refused(tmp_path, capsys):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "checkpoint.json").write_text("{}")
    for cmd in ("run", "demo"):
        assert cli.main([cmd, "--out", str(tmp_path / "old")]) == 2
        assert "already exists" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "old").iterdir()) == ["checkpoint.json"]


def test_bad_argument_from_the_installed_command_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ballplate.cli", "run", "--start", "-0.5,0"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "ballplate run: error: --start (-0.5, 0.0) is off the plate: |x|, |y| must be <= 0.165 m"]


# ------------------------------------------------------------------------------------------- progress
def test_progress_plain_lines_and_tty_line():
    plain = io.StringIO()
    p = Progress(plain, tty=False, interval=1e9, min_gap=0.0)
    for text, key in (("a 1", "acquiring"), ("a 2", "acquiring"), ("t 1", "tracking"), ("t 2", "tracking")):
        p.show(text, key)
    p.finish()
    assert plain.getvalue() == "a 1\nt 1\n"          # one line per phase change on a pipe
    tty = io.StringIO()
    p = Progress(tty, tty=True)
    p.show("first", "x")
    p.show("second", "y")
    p.finish()
    assert tty.getvalue() == "\r\x1b[Kfirst\r\x1b[Ksecond\n"   # one line rewritten in place


# ------------------------------------------------------------------------------------------- with stand-ins
Q_TEST1 = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]   # Test 1's R_d = [e1 e3 -e2] = Rx(+90 deg)


def test_run_ends_when_the_high_level_is_done(fake, tmp_path):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    out = io.StringIO()
    # the stand-in ball is at the goal (in position and orientation) from t = 0.5 s on, before done (0.8 s)
    res = Launcher(cfg, progress=out, children=fake_children(fake, run_dir, high_level={"done_after_statuses": 40},
                                                             robot={"reach_at": 0.5, "goal_q": Q_TEST1}),
                   tty=False).run()
    assert res.exit_code == 0 and res.status == "completed", res.error
    assert res.end_reason.startswith("high level done")
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["status"] == "completed" and rep["end_time"] == pytest.approx(0.8)
    assert rep["config"]["scenario"] == "paper-test-1"
    assert rep["metrics"]["max_path_deviation"] == pytest.approx(0.0, abs=1e-9)   # the fake rolls on the plan
    assert rep["rejections"]["high-level"]["rejected"] == 4
    assert {p: rep["processes"][p]["returncode"] for p in rep["processes"]} == {"robot": 0, "servo": 0,
                                                                               "high-level": 0}
    assert [e["kind"] for e in rep["events"]] == ["phase", "phase", "done"]
    assert "tracking" in out.getvalue()
    # true (ground truth vs the status's reference) beside believed (the status's own 4 mm)
    assert re.search(r"error true +\d+\.\d / believed +4\.0 mm  d_r true \d\.\d\d / believed 0\.20 rad",
                     out.getvalue()), out.getvalue()
    assert rep["metrics"]["final_position_error"] <= 1e-9 and rep["metrics"]["final_orientation_error"] < 1e-6
    for name in ("robot", "servo", "high-level"):
        assert f"{name} stopped" in (run_dir / "logs" / f"{name}.log").read_text()
        assert json.loads((run_dir / "config" / f"{name}.json").read_text())["run_dir"] == str(run_dir)
    assert {p.name for p in res.figures} == {"fig6_path.png", "fig8_errors.png"}
    verify_rrd(run_dir / "recording.rrd")
    assert rep["recording"]["logged"]["ground_truth"] > 0 and rep["recording"]["logged"]["stereo_images"] > 0
    assert rep["recording"]["logged"]["plan"] >= 1


def test_done_out_of_tolerance_fails_with_the_numbers(fake, tmp_path):
    """Done by the high level's account, but the true ball is 19.8 mm and 90 deg from the goal: exit 1."""
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(
        fake, run_dir, high_level={"done_after_statuses": 40})).run()
    rep = json.loads((run_dir / "report.json").read_text())
    m = rep["metrics"]
    assert m["final_position_error"] == pytest.approx(0.033 * 0.6, abs=1e-6)   # y(0.8 s) = -0.047 - 0.033 * 0.4
    assert res.exit_code == 1 and res.status == "failed" == rep["status"]
    assert res.end_reason == rep["end_reason"] == (
        f"out of tolerance: final position error {1000 * m['final_position_error']:.1f} mm > 5 mm, final orientation "
        f"error {m['final_orientation_error']:.3f} rad > 0.05 rad (high level done at t=0.80 s)")
    assert m["final_orientation_error"] == pytest.approx(math.pi / 2)
    lines = summary_lines(res)
    assert lines[0].endswith("failed - " + res.end_reason)
    assert any(ln.startswith("  final position error") and "true" in ln and "believed" in ln and "tolerance 5 mm" in ln
               for ln in lines)


def test_a_looser_tolerance_lets_the_same_run_complete(fake, tmp_path):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir), tolerance_mm=25, tolerance_rad=2.0)
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(
        fake, run_dir, high_level={"done_after_statuses": 40})).run()
    assert res.exit_code == 0 and res.status == "completed" and res.end_reason.startswith("high level done")


@pytest.mark.parametrize("hl, expect", [
    ({}, "duration cap of 1 s reached before done (high level tracking)"),
    ({"phase": "acquiring", "detail": "looking for the ball"},
     "never acquired the ball (duration cap of 1 s reached before done; high level acquiring: looking for the ball)"),
])
def test_a_duration_cap_before_done_fails(fake, tmp_path, hl, expect):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir), duration=1.0)
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(fake, run_dir, high_level=hl)).run()
    rep = json.loads((run_dir / "report.json").read_text())
    assert (res.exit_code, res.status, res.end_reason) == (1, "failed", expect)
    assert (rep["status"], rep["end_reason"]) == ("failed", expect) and rep["end_time"] == pytest.approx(1.0)
    assert rep["metrics"]["ball_on_plate"] is True                   # not what failed it


def test_a_lockstep_run_ends_failed_where_the_high_level_stopped(fake, tmp_path):
    """(The real stack's processes, fakes of them here.) A stopped maneuver is never resumed: the run ends at the
    first stopped status, not at its cap, and says why."""
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir), duration=30.0)
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(
        fake, run_dir, high_level={"phase": "stopped", "detail": "vision lost for 0.26 s"})).run()
    rep = json.loads((run_dir / "report.json").read_text())
    assert (res.exit_code, res.status) == (1, "failed")
    assert re.fullmatch(r"high level stopped at t=\d+\.\d\d s: vision lost for 0\.26 s", res.end_reason), res.end_reason
    assert rep["end_reason"] == res.end_reason and rep["end_time"] < 5.0            # long before the 30 s cap
    assert rep["metrics"]["ball_on_plate"] is True


def test_a_high_level_error_state_ends_the_run_failed(fake, tmp_path):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    why = "plan refused: the paper plan leaves the workspace: waypoint 3 of 4 at (-0.2441, 0.0533) m"
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(
        fake, run_dir, high_level={"error_after_statuses": 5, "error_detail": why})).run()
    assert res.exit_code == 1 and res.status == "failed"
    assert res.end_reason.startswith(f"high-level: lifecycle error: {why}")


def test_a_process_dying_mid_run_fails_the_run(fake, tmp_path):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(
        fake, run_dir, high_level={"die_after_statuses": 10})).run()
    assert res.exit_code == 1 and res.status == "failed"
    assert res.end_reason.startswith("high-level: exited during the run (exit status 3)")


def test_the_ball_leaving_the_plate_ends_the_run(fake, tmp_path):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    res = Launcher(cfg, progress=io.StringIO(), children=fake_children(fake, run_dir, robot={"roll_off": True})).run()
    assert res.exit_code == 1 and res.status == "failed"
    assert res.end_reason.startswith("the ball left the plate at t=1.5")     # y = -0.047 - 0.1 t passes -0.2
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["metrics"]["ball_on_plate"] is False
    assert rep["metrics"]["sim_time"][1] == pytest.approx(rep["end_time"])  # the records end where it fell
    assert "ball_off_plate" in [e["kind"] for e in rep["events"]]


def test_a_failing_process_is_named_with_its_log(fake, tmp_path):
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("regulation", out_dir=str(run_dir))
    children = fake_children(fake, run_dir, servo={"fail": "no joint limits"})
    res = Launcher(cfg, progress=io.StringIO(), children=children).run()
    assert res.exit_code == 1 and res.status == "failed"
    assert res.error.startswith("servo: exited during start-up (exit status 3)")
    assert "servo: failing on purpose: no joint limits" in res.error       # the tail of its log
    assert str(run_dir / "logs" / "servo.log") in res.error
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["status"] == "failed" and rep["processes"]["servo"]["returncode"] == 3
    assert all(p["returncode"] is not None for p in rep["processes"].values())   # the others were stopped


def test_a_real_service_with_a_bad_config_is_reported(fake, tmp_path):
    """The real ``ballplate service servo`` refuses an unknown config key; the launcher names it and its log."""
    pytest.importorskip("services.servo.service")
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("regulation", out_dir=str(run_dir))
    children = [c for c in fake_children(fake, run_dir) if c.name != "servo"]
    children.append(ChildSpec("servo", {**cfg.servo_config(str(run_dir)), "no_such_key": 1}))   # default argv
    res = Launcher(cfg, progress=io.StringIO(), children=children).run()
    assert res.exit_code == 1
    assert res.error.startswith("servo: exited during start-up (exit status 2)")
    assert "no_such_key" in res.error


LAUNCH_WITH_FAKES = textwrap.dedent('''
    import sys
    from pathlib import Path
    from ballplate.launcher import ChildSpec, Launcher
    from ballplate.scenarios import RunConfig
    fake, run_dir = sys.argv[1], Path(sys.argv[2])
    cfg = RunConfig.build("paper-test-1", out_dir=str(run_dir))
    children = [ChildSpec(r, {"run_dir": str(run_dir)}, argv=[sys.executable, fake, r, str(run_dir / "config" / f"{r}.json")])
                for r in ("robot", "servo", "high-level")]
    sys.exit(Launcher(cfg, tty=False, children=children).run().exit_code)
''')


def wait_for_text(path: Path, text: str, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        assert proc.poll() is None, f"launcher exited early: {path.read_text(errors='replace') if path.exists() else ''}"
        time.sleep(0.1)
    pytest.fail(f"{text!r} never appeared in {path}")


def check_interrupted_records(run_dir: Path) -> dict:
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["status"] == "interrupted" and rep["end_reason"] == "SIGINT"
    for name, p in rep["processes"].items():
        assert p["returncode"] is not None, name
        assert not pid_alive(p["pid"]), name
    lines = (run_dir / "ground_truth.csv").read_text().splitlines()
    assert lines[0] == "t,x,y,z,qw,qx,qy,qz,plate_roll,plate_pitch" and len(lines) > 10
    assert (run_dir / "ground_truth.csv").read_text().endswith("\n")          # closed, not cut mid-line
    assert rep["metrics"]["samples"] == len(lines) - 1
    verify_rrd(run_dir / "recording.rrd")
    from mcap.reader import make_reader

    with open(run_dir / "bus.mcap", "rb") as f:   # the bus recording was finished too: its summary and counts
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        assert "ballplate.recording" in {m.name for m in reader.iter_metadata()}
    assert rep["bus_recording"]["messages"] == summary.statistics.message_count - rep["bus_recording"]["views"] * 2
    return rep


def test_sigint_mid_run_leaves_complete_records(fake, tmp_path):
    run_dir = tmp_path / "run"
    script = tmp_path / "launch.py"
    script.write_text(LAUNCH_WITH_FAKES)
    err = tmp_path / "stderr.txt"
    with err.open("w") as ferr:
        proc = subprocess.Popen([sys.executable, str(script), str(fake), str(run_dir)], stdout=subprocess.DEVNULL,
                                stderr=ferr, cwd=Path(__file__).parents[1])
        try:
            wait_for_text(err, "tracking", proc)
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert code == 130, err.read_text()
    assert "completing the records" in err.read_text()
    rep = check_interrupted_records(run_dir)
    assert rep["processes"]["robot"]["stopped_with"] == "SIGTERM"
    assert {p["returncode"] for p in rep["processes"].values()} == {0}      # all stopped cleanly by SIGTERM


# ------------------------------------------------------------------------------------------- the router service
def test_router_service_serves_until_sigterm(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = tmp_path / "router.json"
    conf.write_text(json.dumps({"listen": [endpoint]}))
    log = (tmp_path / "router.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "ballplate.cli", "service", "router", "--config", str(conf)],
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        a = Node("a", BusConfig(connect=[endpoint])).open(timeout=60)
        b = Node("b", BusConfig(connect=[endpoint])).open(timeout=60)
        try:
            deadline = time.monotonic() + 30
            while "b" not in a.alive_nodes() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert {"a", "b"} <= a.alive_nodes()           # the two clients meet through the router
        finally:
            a.close()
            b.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"listen": [endpoint], "port": 1}))
    res = subprocess.run([sys.executable, "-m", "ballplate.cli", "service", "router", "--config", str(bad)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "router config: unknown key(s) port" in res.stderr


# ------------------------------------------------------------------------------------------- the real stack
@pytest.mark.e2e
def test_sigint_to_ballplate_run_leaves_complete_records(tmp_path):
    """Ctrl-C in the middle of a real run (kinematic driver, lockstep): every record is complete."""
    pytest.importorskip("hil_sim.robot_process")
    pytest.importorskip("services.highlevel.service")
    run_dir = tmp_path / "run"
    err = tmp_path / "stderr.txt"
    with err.open("w") as ferr:
        proc = subprocess.Popen([sys.executable, "-m", "ballplate.cli", "run", "--scenario", "paper-test-1",
                                 "--driver", "kinematic", "--out", str(run_dir)],
                                stdout=subprocess.DEVNULL, stderr=ferr)
        try:
            wait_for_text(err, "tracking", proc, timeout=600)
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=180)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert code == 130, err.read_text()
    rep = check_interrupted_records(run_dir)
    assert (run_dir / "plan.json").exists() and (run_dir / "estimates.csv").exists()
    assert rep["metrics"]["ball_on_plate"] is True


def test_the_monitor_takes_the_truth_at_the_status_time():
    """The progress line's true error is the ground truth at the status's own time, not the latest one (the ball
    moves ~1.6 mm in a 20 ms frame at 8 cm/s: comparing across times would show a gap that is not there)."""
    from ballplate.monitor import Monitor
    from ballplate.progress import status_line
    from ballplate_common import keys, messages as m
    from ballplate_runtime.bus import Event

    mon = Monitor(goal=(0.08, -0.08), goal_rotation=RunConfig.build("paper-test-1").goal_rotation)
    for k in range(41):                                             # the ball rolls 0.1 m/s along -y, at the goal R
        gt = m.GroundTruth(stamp=0.005 * k, seq=k, position=[0.08, -0.05 - 0.0005 * k, 0.035], quaternion=Q_TEST1,
                           plate_roll=0.0, plate_pitch=0.0)
        mon._on(Event(keys.GROUND_TRUTH.name, "gt", gt))
    st = m.HighLevelStatus(stamp=0.1, seq=5, phase="tracking", segment=1, progress=0.5, reference=[0.08, -0.06],
                           tracking_error=0.0003, orientation_error=0.02, rejected=0, done=False)
    mon._on(Event(keys.HIGHLEVEL_STATUS.name, "st", st))
    pos, d_r = mon.true_errors(st.reference, st.stamp)
    assert pos == pytest.approx(0.0, abs=1e-12) and d_r == pytest.approx(0.0, abs=1e-6)   # at t = 0.1: y = -0.06
    assert mon.true_errors(st.reference)[0] == pytest.approx(0.01)                       # the latest: y = -0.07
    text, key = status_line(mon)
    assert key == "tracking" and "error true   0.0 / believed   0.3 mm  d_r true 0.00 / believed 0.02 rad" in text
    assert mon.acquired and not Monitor().acquired


def test_a_run_is_judged_on_the_status_at_its_end_not_the_last_that_came_in():
    """Frames the high level processed while the stack was being stopped (after the run's end) do not change its
    verdict: the status judged is the latest stamped at or before the end, and "acquired" is as of then."""
    from ballplate.monitor import Monitor
    from ballplate_common import keys, messages as m
    from ballplate_runtime.bus import Event

    mon = Monitor()
    for k, (phase, detail) in enumerate([("acquiring", "ball at rest, converging (21/25)"),
                                         ("acquiring", "ball at rest, converging (22/25)"),
                                         ("acquiring", "ball at rest, converging (23/25)"),
                                         ("planning", "")]):
        st = m.HighLevelStatus(stamp=0.96 + 0.02 * k, seq=k, phase=phase, segment=0, progress=0.0, reference=[],
                               tracking_error=0.0, orientation_error=0.0, rejected=0, done=False, detail=detail)
        mon._on(Event(keys.HIGHLEVEL_STATUS.name, "st", st))
    last, acquired = mon.status_at(1.0)
    assert last.detail == "ball at rest, converging (23/25)" and not acquired
    assert mon.status_at(0.97)[0].detail.endswith("(21/25)")
    assert mon.status_at(0.5) == (None, False)
    assert mon.status_at(None) == (mon.status, True) and mon.status.phase == "planning"
    assert mon.status_at(1.02)[1]


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_lockstep_run_whose_high_level_stopped_is_over_there(tmp_path, clock):
    """A stopped maneuver is never resumed: a lockstep run ends failed at the stop, naming it, instead of ticking
    on to its duration cap (a campaign trial's 120 s). A realtime run keeps its duration (there a stop may be the
    machine's load). The watch loop, fed like the bus feeds it."""
    from types import SimpleNamespace

    from ballplate.launcher import _Signals
    from ballplate.monitor import Monitor
    from ballplate_common import keys, messages as m
    from ballplate_runtime.bus import Event

    cfg = RunConfig.build("paper-test-1", driver="kinematic", clock=clock, duration=0.5,
                          out_dir=str(tmp_path / "run"))
    (tmp_path / "run").mkdir()
    mon = Monitor()
    mon.node = SimpleNamespace(router_lost_at=None)
    for k in range(101):
        mon._on(Event(keys.GROUND_TRUTH.name, "gt", m.GroundTruth(
            stamp=0.005 * k, seq=k, position=[0.0, 0.0, 0.035], quaternion=[1.0, 0.0, 0.0, 0.0],
            plate_roll=0.0, plate_pitch=0.0)))
    for t, phase, detail in ((0.2, "tracking", ""), (0.32, "stopped", "vision lost for 0.26 s (coast limit 0.25 s)"),
                             (0.34, "stopped", "holding it at (0.010, 0.000) m")):
        mon._on(Event(keys.HIGHLEVEL_STATUS.name, "st", m.HighLevelStatus(
            stamp=t, seq=int(t * 50), phase=phase, segment=1, progress=0.3, reference=[], tracking_error=0.0,
            orientation_error=0.0, rejected=0, done=False, detail=detail)))
    stack = SimpleNamespace(exited=lambda: [], children={}, endpoint="tcp/127.0.0.1:0")
    status, reason, t_end = Launcher(cfg, progress=io.StringIO())._watch(stack, mon, _Signals())
    if clock == "lockstep":
        assert (status, t_end) == ("failed", pytest.approx(0.32))
        assert reason == "high level stopped at t=0.32 s: vision lost for 0.26 s (coast limit 0.25 s)"
    else:
        assert status == "cap" and t_end == pytest.approx(0.5)


@pytest.mark.e2e
def test_the_real_high_level_refuses_an_unsafe_plan_and_the_run_fails(tmp_path):
    """The real stack (kinematic, lockstep) with the high level's bound tightened to 0.10 m: Test 1's paper plan
    (out to y = 0.118 m, planned from the measured start) is refused, never executed, and the run ends failed
    naming the waypoint, the ball held on the plate."""
    pytest.importorskip("hil_sim.robot_process")
    run_dir = tmp_path / "run"
    cfg = RunConfig.build("paper-test-1", driver="kinematic", out_dir=str(run_dir))
    res = Launcher(cfg, overrides={"high-level": {"plan_bound": 0.10}}, progress=io.StringIO()).run()
    assert res.exit_code == 1 and res.status == "failed"
    assert re.match(r"high-level: lifecycle error: plan refused: the paper plan leaves the workspace: waypoint 2 of 4 "
                    r"at \(0\.080\d, 0\.11\d\d\) m is outside \|x\|, \|y\| <= 0\.100 m", res.end_reason), res.end_reason
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["status"] == "failed" and rep["end_reason"] == res.end_reason
    assert not (run_dir / "plan.json").exists() and rep["metrics"]["ball_on_plate"] is True
    assert rep["metrics"]["max_abs_xy"] < 0.1                       # never moved towards the plan


@pytest.mark.e2e
def test_ballplate_run_that_never_sees_the_ball_exits_1_saying_so(tmp_path):
    """The real stack, the camera blind from t = 0 (a vision blackout longer than the run): capped at 3 s, exit
    1, and the one line of the summary says the high level never acquired the ball."""
    pytest.importorskip("hil_sim.robot_process")
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "ballplate.cli", "run", "--driver", "kinematic", "--duration", "3",
                           "--fault", "vision-blackout@0+100", "--out", str(run_dir)],
                          capture_output=True, text=True, timeout=600)
    rep = json.loads((run_dir / "report.json").read_text())
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert rep["status"] == "failed" and rep["end_reason"].startswith(
        "never acquired the ball (duration cap of 3 s reached before done; high level acquiring")
    assert f"failed - {rep['end_reason']}" in proc.stderr and proc.stdout == ""
    assert rep["metrics"]["believed_final_position_error"] is None          # it had no belief about the ball
    assert rep["metrics"].get("vision_frames", 0) == 0


# ------------------------------------------------------------------ typed child configs
@pytest.mark.parametrize("scenario, clock, ball", [("paper-test-1", "lockstep", "marked"),
                                                   ("paper-test-2", "realtime", "plain"),
                                                   ("regulation", "lockstep", "plain")])
def test_the_launcher_builds_each_childs_typed_config_and_writes_all_of_it(tmp_path, scenario, clock, ball):
    """Every child's config is its process's own Config, built in the launcher (before anything starts), and
    the file the child reads holds every field of it: the process rebuilds exactly that config."""
    from dataclasses import fields

    from ballplate.processes import process_module

    cfg = RunConfig.build(scenario, clock=clock, ball=ball, realism="paper", out_dir=str(tmp_path / "run"))
    specs = Launcher(cfg).child_specs()
    assert [s.name for s in specs] == ["robot", "servo", "high-level"]
    for s in specs:
        config_class = process_module(s.name).Config
        assert type(s.config) is config_class
        written = json.loads(json.dumps(s.config_json()))
        assert set(written) == {f.name for f in fields(config_class)}
        assert config_class.from_dict(written) == s.config
    assert specs[0].config.clock == clock and specs[2].config.ball_markers == (ball == "marked")


def test_a_child_config_the_launcher_got_wrong_fails_before_any_process_starts(tmp_path):
    from ballplate.stack import LaunchError

    cfg = RunConfig.build("paper-test-1", out_dir=str(tmp_path / "run"))
    with pytest.raises(LaunchError, match=r"^servo: invalid config \(ServoConfig: unknown key\(s\) watchdog_timout"):
        Launcher(cfg, overrides={"servo": {"watchdog_timout": 0.1}}).child_specs()
    with pytest.raises(LaunchError, match=r"^high-level: invalid config .*max_corrections"):
        Launcher(cfg, overrides={"high-level": {"max_corrections": "four"}}).child_specs()
    assert not (tmp_path / "run").exists()          # nothing written, nothing started
