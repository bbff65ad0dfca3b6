"""``ballplate campaign`` (issue 16): the draws, the Wilson interval, the records, and campaigns on a local Ray.

The campaigns here use the kinematic driver and 1 s trials (``--duration 1``: they end "failed: duration cap",
which is all a campaign needs to show that it records a run's verdict); Ray's start-up costs several seconds,
so the few campaigns run once per module (``campaigns``) and the asserts share them:

* ``main``: 2 trials on 2 workers at once; both trials are then rerun alone, one after the other, from the
  ``command`` the campaign recorded: the same verdicts and the same ground truth up to the run's end.
* ``timeouts``: a ``--trial-timeout`` no trial can meet: each is recorded failed with its reason and the
  campaign goes on to the next; then ``--resume`` with more trials, interrupted by SIGINT after one more: it
  left the finished trials alone, ran the new one, and its campaign.json is whole and says interrupted.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from ballplate import campaign as cp
from ballplate.cli import build_parser
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.realism import KEYS, PROFILES, Realism
from tests.support import ballplate as ballplate_cmd

Z95 = 1.959963984540054


# ------------------------------------------------------------------------------------------- pure parts
def wilson_by_hand(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(0, 10), (10, 10), (95, 100), (1, 3), (50, 100), (19, 20)])
def test_wilson_interval_is_the_score_interval(k, n):
    lo, hi = cp.wilson_interval(k, n)
    assert (lo, hi) == pytest.approx(wilson_by_hand(k, n), abs=1e-9)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_known_values():
    assert cp.wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert cp.wilson_interval(95, 100) == pytest.approx((0.88825, 0.97846), abs=1e-5)
    assert cp.wilson_interval(0, 0) == (0.0, 1.0)


def cfg_(**kw) -> cp.CampaignConfig:
    return cp.CampaignConfig(**{"trials": 5, "out": "/nonexistent", "realism": "paper", **kw}).check()


def test_draws_are_per_trial_and_seeded():
    a, b = cfg_(trials=3), cfg_(trials=50)
    assert [cp.draw_trial(a, i) for i in range(3)] == [cp.draw_trial(b, i) for i in range(3)]   # independent of N
    other = cfg_(seed=1)
    assert cp.draw_trial(a, 0)["seed"] != cp.draw_trial(other, 0)["seed"]
    assert cp.draw_trial(a, 0)["start"] != cp.draw_trial(other, 0)["start"]
    seeds = {cp.draw_trial(b, i)["seed"] for i in range(50)}
    assert len(seeds) == 50


def test_problems_fill_the_workspace_and_so3():
    c = cfg_(trials=400)
    half = DEFAULT_PARAMS.workspace_half
    trials = [cp.draw_trial(c, i) for i in range(400)]
    pts = np.array([t["start"] for t in trials] + [t["goal"] for t in trials])
    assert np.all(np.abs(pts) <= half)
    assert pts.min() < -0.9 * half and pts.max() > 0.9 * half        # uniform over the whole square
    assert abs(float(np.mean(pts))) < 0.01
    Rs = np.array([np.reshape(t["goal_rotation"], (3, 3)) for t in trials])
    for R in Rs[:20]:
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    # uniform on SO(3): the rotated z axis is uniform on the sphere (mean ~0, each coordinate's mean square 1/3)
    z = Rs[:, :, 2]
    assert np.all(np.abs(z.mean(axis=0)) < 0.1) and np.all(np.abs((z ** 2).mean(axis=0) - 1 / 3) < 0.06)


def test_imperfections_are_drawn_around_the_profile():
    c = cfg_(trials=100)
    centre = Realism("paper").values
    draws = [cp.draw_trial(c, i)["perturb"] for i in range(100)]
    assert set(draws[0]) == {k for k in KEYS if centre[k] != KEYS[k].default}   # every key the profile moves
    for key in draws[0]:
        d, c0 = KEYS[key].default, centre[key]
        vals = np.array([p[key] for p in draws])
        u = (vals - d) / (c0 - d)
        assert np.all(u >= 0.5 - 1e-3) and np.all(u <= 1.5 + 1e-3), key
        assert u.min() < 0.7 and u.max() > 1.3, key                   # the whole spread is used
        assert np.all((vals >= KEYS[key].lo) & (vals <= KEYS[key].hi))
    exact = cp.draw_trial(cfg_(spread=0.0), 0)["perturb"]
    assert exact == {k: float(f"{v:.4g}") for k, v in PROFILES["paper"].items()}
    # --perturb moves a centre; a key set to its ideal value is passed on as such (not the profile's)
    moved = cp.draw_trial(cfg_(spread=0.0, perturb=("camera.rig_offset_mm=3", "image.blur_px=0")), 0)["perturb"]
    assert moved["camera.rig_offset_mm"] == 3.0 and moved["image.blur_px"] == 0.0
    assert cp.draw_trial(cfg_(realism="ideal"), 0)["perturb"] == {}


def test_the_recorded_argv_is_the_trial(tmp_path):
    """The argv of a trial, parsed by ``ballplate run`` itself, is exactly the drawn problem and imperfections."""
    from ballplate.commands.run import config_from_args

    c = cfg_(duration=7.5, ball="plain")
    t = cp.draw_trial(c, 3)
    argv = cp.trial_argv(c, t, tmp_path / "t3")
    assert argv[1:4] == ["-m", "ballplate", "run"]
    args = build_parser().parse_args(argv[3:])
    rc = config_from_args(args)
    assert rc.scenario == "custom" and rc.planner == "shortest" and rc.controller == "ipbc"
    assert list(rc.start) == t["start"] and list(rc.goal) == t["goal"]
    assert list(rc.goal_rotation) == t["goal_rotation"] and rc.seed == t["seed"]
    assert rc.realism.values == Realism("paper", t["perturb"]).values
    assert rc.duration == 7.5 and rc.ball == "plain" and rc.clock == "lockstep"


def test_failure_causes():
    f = cp.failure_cause
    assert f({"success": True, "status": "completed"}) is None
    assert f({"success": False, "status": "timeout", "reason": "x"}) == "trial timeout"
    assert f({"success": False, "status": "failed", "reason": "out of tolerance: final orientation error "
                                                                "0.1 rad > 0.05 rad (done)"}) == \
        "orientation out of tolerance"
    assert f({"success": False, "status": "failed", "reason": "out of tolerance: final position error 9 mm > "
              "5 mm, final orientation error 0.1 rad > 0.05 rad"}) == "position and orientation out of tolerance"
    assert f({"success": False, "status": "failed", "reason": "the ball left the plate at t=3.1 s"}) == \
        "ball left the plate"


def test_records_of_another_host_come_back_packed(tmp_path):
    """A trial on another node writes to a temporary directory there and returns it in its result; the driver
    unpacks it where the trial's records belong. (A stand-in for ``ballplate run`` writes the records.)"""
    import sys

    fake = [sys.executable, "-c", "import json, pathlib, sys; p = pathlib.Path(sys.argv[-1]); p.mkdir(); "
            "(p / 'report.json').write_text(json.dumps({'status': 'completed', 'end_reason': 'done', "
            "'end_time': 0.01, 'metrics': {'final_position_error': 0.001, 'final_orientation_error': 0.01, "
            "'sim_time': [0, 0.01]}})); (p / 'ground_truth.csv').write_text('t,x\\n0,1\\n0.005,2\\n0.01,3\\n0.015,4\\n')"]
    dest = tmp_path / "campaign" / "trials" / "0000"
    dest.parent.mkdir(parents=True)
    res = cp.run_trial(fake, str(dest), driver_host="not-this-host", timeout=120)
    assert not dest.exists() and res["records"]                      # nothing written here by the "remote" task
    assert res["status"] == "completed" and res["success"] and res["ground_truth_rows"] == 3   # up to end_time
    assert res["command"][-2:] == ["--out", str(dest)]
    cp.unpack_dir(res["records"], dest)
    assert json.loads((dest / "report.json").read_text())["status"] == "completed"
    assert (dest / "campaign-trial.log").read_text().startswith("$ ")
    local = cp.run_trial(fake, str(dest.parent / "0001"), driver_host=__import__("socket").gethostname(),
                         timeout=120)
    assert "records" not in local and (dest.parent / "0001" / "report.json").is_file()


def test_outputs_have_the_issues_fields(tmp_path):
    c = cfg_(trials=3, out=str(tmp_path))
    results = {}
    for i, (ok, pos, rot) in enumerate([(True, 0.001, 0.01), (False, 0.009, 0.2), (True, 0.002, 0.03)]):
        t = cp.draw_trial(c, i)
        results[i] = {**t, "realism": {}, "status": "completed" if ok else "failed", "success": ok,
                      "reason": "done" if ok else "out of tolerance: final position error 9 mm > 5 mm",
                      "final_position_error": pos, "final_orientation_error": rot, "run_dir": f"trials/{i:04d}",
                      "command": ["x"]}
    s = cp.summarize(c, results, 12.0)
    cp.write_outputs(tmp_path, s)
    cp.campaign_figure(s, tmp_path / "campaign.png")
    d = json.loads((tmp_path / "campaign.json").read_text())
    assert {"trials", "successes", "success_rate", "success_rate_ci95", "final_position_error",
            "final_orientation_error", "wall_s", "config", "results"} <= set(d)
    assert d["trials"] == 3 and d["successes"] == 2 and d["success_rate"] == pytest.approx(2 / 3)
    assert d["success_rate_ci95"] == pytest.approx(list(wilson_by_hand(2, 3)))
    assert d["final_position_error"]["max"] == 0.009 and d["final_position_error"]["median"] == 0.002
    assert set(d["final_orientation_error"]) >= {"median", "p95", "max"}
    assert d["failures_by_cause"] == {"position out of tolerance": 1}
    for r in d["results"]:
        assert {"trial", "seed", "start", "goal", "goal_rotation", "realism", "status", "success",
                "final_position_error", "final_orientation_error", "run_dir", "command"} <= set(r)
    rows = (tmp_path / "campaign.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("trial,seed,status,success")
    assert (tmp_path / "campaign.png").stat().st_size > 10_000


# ------------------------------------------------------------------------------------------- bad arguments
def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("extra,word", [
    (["--trials", "0"], "--trials must be >= 1"),
    (["--trials", "2", "--realism", "kind"], "unknown realism profile"),
    (["--trials", "2", "--perturb", "camera.nope=1"], "unknown realism key"),
    (["--trials", "2", "--perturb", "image.contrast=3"], "outside"),
    (["--trials", "2", "--trial-timeout", "0"], "--trial-timeout"),
    (["--trials", "2", "--ray-address", f"127.0.0.1:{_closed_port()}"], "cannot reach it"),
    (["--trials", "2", "--resume"], "no campaign.json"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, extra, word):
    out = tmp_path / "c"
    res = subprocess.run([*ballplate_cmd(), "campaign", "--out", str(out), *extra], capture_output=True, text=True,
                         timeout=120, stdin=subprocess.DEVNULL)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in res.stderr, res.stderr
    assert not out.exists()                                          # nothing was written


# ------------------------------------------------------------------------------------------- campaigns
SHORT = ["--driver", "kinematic", "--duration", "1", "--realism", "paper"]


def _campaign(out: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([*ballplate_cmd(), "campaign", "--out", str(out), *SHORT, *args, "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)


def _load(out: Path) -> dict:
    return json.loads((out / "campaign.json").read_text())


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    d = tmp_path_factory.mktemp("campaigns")
    main, tmo = d / "main", d / "timeouts"
    # the two campaigns at once: the timeouts one mostly waits
    p_main = _campaign(main, "--trials", "2", "--workers", "2", "--trial-timeout", "600")
    p_tmo = _campaign(tmo, "--trials", "2", "--workers", "1", "--trial-timeout", "2")
    out = {"main": p_main.communicate(timeout=900), "timeouts": p_tmo.communicate(timeout=900)}
    out["main_code"], out["timeouts_code"] = p_main.returncode, p_tmo.returncode
    out["timeouts_first"] = _load(tmo) if tmo.joinpath("campaign.json").is_file() else None
    # --resume with one more trial than before and a fourth; SIGINT once the third is recorded
    p_res = _campaign(tmo, "--trials", "4", "--workers", "1", "--trial-timeout", "2", "--resume")
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and p_res.poll() is None:
        try:
            if _load(tmo)["finished"] >= 3:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.5)
    if p_res.poll() is None:
        p_res.send_signal(signal.SIGINT)
    out["resume"] = p_res.communicate(timeout=300)
    out["resume_code"] = p_res.returncode
    # the main campaign's trials rerun alone, one after the other, from their recorded commands
    reruns = []
    for r in _load(main)["results"] if main.joinpath("campaign.json").is_file() else []:
        cmd = list(r["command"])
        again = d / f"rerun{r['trial']}"
        cmd[cmd.index("--out") + 1] = str(again)
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL,
                             env={k: v for k, v in os.environ.items() if k != "BALLPLATE_ZENOH_CONNECT"})
        reruns.append((r, again, res.returncode))
    out.update(dirs={"main": main, "timeouts": tmo}, reruns=reruns)
    return out


@pytest.mark.e2e
def test_campaign_records_every_trial(campaigns):
    main = campaigns["dirs"]["main"]
    assert campaigns["main_code"] == 0, campaigns["main"][1][-2000:]
    d = _load(main)
    assert json.loads(campaigns["main"][0]) == d                     # --json prints campaign.json's object
    assert d["trials"] == d["finished"] == 2 and d["complete"] and not d["interrupted"]
    for r in d["results"]:
        rep = json.loads((main / r["run_dir"] / "report.json").read_text())
        assert r["status"] == rep["status"] == "failed" and not r["success"] and r["exit_code"] == 1
        assert r["reason"] == rep["end_reason"]                      # the run's own verdict
        assert r["final_position_error"] == rep["metrics"]["final_position_error"]   # ground truth, not belief
        assert r["final_orientation_error"] == rep["metrics"]["final_orientation_error"]
        assert rep["config"]["seed"] == r["seed"] and rep["config"]["start"] == r["start"]
        assert rep["config"]["realism"]["values"] == r["realism"]["values"]
        assert r["ground_truth_rows"] == 201                         # 1 s every 5 ms, t = 0 included
    assert (main / "campaign.csv").read_text().count("\n") == 3 and (main / "campaign.png").is_file()
    # the two ran at the same time, each on its own stack (router on its own port)
    a, b = d["results"]
    assert a["started_at"] < b["finished_at"] and b["started_at"] < a["finished_at"]
    ports = set()
    for r in d["results"]:
        log = (main / r["run_dir"] / "logs" / "launcher.log").read_text()
        ports |= set(re.findall(r"router listening on tcp/127\.0\.0\.1:(\d+)", log))
    assert len(ports) == 2
    assert "campaign: 2/2 done" in campaigns["main"][1]              # the progress line


@pytest.mark.e2e
def test_concurrent_trials_equal_the_same_trials_run_alone(campaigns):
    """Each trial rerun alone, after the other, from its recorded ``command``: the same verdict, the same errors
    and the same ground truth rows (byte for byte) up to the run's end. (The rows after it are the shutdown
    tail, as long as stopping the robot takes: not part of any figure, and not compared.)"""
    main = campaigns["dirs"]["main"]
    assert len(campaigns["reruns"]) == 2
    for r, again, code in campaigns["reruns"]:
        assert code == r["exit_code"]
        mine = json.loads((main / r["run_dir"] / "report.json").read_text())
        alone = json.loads((again / "report.json").read_text())
        assert alone["status"] == mine["status"] and alone["end_reason"] == mine["end_reason"]
        assert alone["end_time"] == mine["end_time"]
        assert alone["metrics"]["final_position_error"] == mine["metrics"]["final_position_error"]
        assert alone["metrics"]["final_orientation_error"] == mine["metrics"]["final_orientation_error"]
        a = cp.judged_ground_truth(main / r["run_dir"], mine["end_time"])
        b = cp.judged_ground_truth(again, alone["end_time"])
        assert len(a) == 202 and a == b
        assert hashlib.sha256(("\n".join(b) + "\n").encode()).hexdigest() == r["ground_truth_sha256"]
    # and the two trials are different problems
    (r0, _, _), (r1, _, _) = campaigns["reruns"]
    assert r0["ground_truth_sha256"] != r1["ground_truth_sha256"]


@pytest.mark.e2e
def test_a_trial_over_its_timeout_is_recorded_failed_and_the_campaign_goes_on(campaigns):
    assert campaigns["timeouts_code"] == 0, campaigns["timeouts"][1][-2000:]
    first = campaigns["timeouts_first"]
    assert first is not None and first["finished"] == 2 and first["successes"] == 0
    for r in first["results"]:
        assert r["status"] == "timeout" and not r["success"]
        assert r["reason"].startswith("exceeded --trial-timeout 2 s")
    assert first["failures_by_cause"] == {"trial timeout": 2}
    assert first["success_rate"] == 0.0 and first["success_rate_ci95"][0] == 0.0


@pytest.mark.e2e
def test_resume_skips_finished_trials_and_ctrl_c_leaves_a_consistent_campaign(campaigns):
    tmo = campaigns["dirs"]["timeouts"]
    first = campaigns["timeouts_first"]
    assert campaigns["resume_code"] == 130, campaigns["resume"][1][-2000:]
    assert "resuming" in campaigns["resume"][1] and "2 of 4 trials finished, 2 to run" in campaigns["resume"][1]
    d = _load(tmo)                                                   # whole JSON after the interrupt
    assert d["interrupted"] and not d["complete"] and d["trials"] == 4
    assert d["finished"] == len(d["results"]) == 3
    assert [r["trial"] for r in d["results"]] == [0, 1, 2]           # trial 3 was running: not recorded
    assert d["results"][:2] == first["results"]                      # finished trials were not rerun
    assert d["results"][2]["status"] == "timeout"
    assert d["wall_s"] > first["wall_s"]
    rows = (tmo / "campaign.csv").read_text().splitlines()
    assert len(rows) == 4


def test_the_bench_figure_is_asked_for_by_name_only():
    from ballplate.lab import bench

    assert bench.parse_only("campaign_trials_per_hour") == {"campaign_trials_per_hour"}
    assert "campaign_trials_per_hour" not in bench.FIGURES          # minutes of wall: never in the default set
    lines = bench.summary_lines({"campaign_trials_per_hour": {"by_workers": {"2": {
        "trials_per_hour": 7.5, "finished": 4, "campaign_wall_s": 1920.0, "trials_per_hour_including_startup": 7.0}}}})
    assert any(ln.startswith("campaign trials per hour, 2 worker(s): 7.5 (4 trials in 1920 s") for ln in lines)


def test_a_stack_that_did_not_come_up_is_run_again_once(tmp_path):
    """Only the launcher's start-up timeout (the machine too loaded for a process to import in time) is retried,
    once; the result says so. (A stand-in for ``ballplate run``: it fails that way on its first call.)"""
    import sys

    marker = tmp_path / "calls"
    script = ("import json, pathlib, sys; m = pathlib.Path(%r); n = int(m.read_text()) + 1 if m.exists() else 1; "
              "m.write_text(str(n)); p = pathlib.Path(sys.argv[-1]); p.mkdir(); "
              "reason = 'high-level: not up on the bus after 120 s (log: x)' if n == 1 else 'done'; "
              "(p / 'report.json').write_text(json.dumps({'status': 'failed' if n == 1 else 'completed', "
              "'end_reason': reason, 'metrics': {}})); sys.exit(1 if n == 1 else 0)") % str(marker)
    res = cp.run_trial([sys.executable, "-c", script], str(tmp_path / "t"), __import__("socket").gethostname(), 60)
    assert res["status"] == "completed" and res["success"] and res["attempts"] == 2
    assert res["retried"] == ["high-level: not up on the bus after 120 s"]
    marker.unlink()
    never = script.replace("if n == 1 else 'done'", "if n >= 1 else 'done'").replace("if n == 1 else 'completed'",
                                                                                       "if n >= 1 else 'completed'")
    res = cp.run_trial([sys.executable, "-c", never], str(tmp_path / "u"), __import__("socket").gethostname(), 60)
    assert res["status"] == "failed" and res["attempts"] == 2 and int(marker.read_text()) == 2   # once, not more
    assert cp.failure_cause(res) == "stack not up in time"
