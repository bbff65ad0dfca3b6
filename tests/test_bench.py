"""``ballplate bench``: the cheap figures in-process (structure, positive finite numbers; never timing
thresholds), the join of the realtime timing logs into the end-to-end figure, and the CLI's one-line errors.
The full bench (stack runs) is not run here."""
from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ballplate.lab import bench
from tests.support import ballplate as ballplate_cmd

STATS = {"n", "min", "median", "p99", "max"}


def ballplate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ballplate_cmd(), *args], capture_output=True, text=True, timeout=120)


def assert_stats(d: dict, n: int | None = None, positive: bool = True) -> None:
    assert STATS <= set(d), d
    if n is not None:
        assert d["n"] == n
    vals = [d[k] for k in ("min", "median", "p99", "max")]
    assert all(isinstance(v, float) and math.isfinite(v) for v in vals), d
    assert all(v > 0 for v in vals) if positive else all(v >= 0 for v in vals), d
    assert d["min"] <= d["median"] <= d["p99"] <= d["max"]


def test_stats():
    assert bench.stats([]) == {"n": 0}
    s = bench.stats(range(1, 101))
    assert s["n"] == 100 and s["min"] == 1 and s["max"] == 100 and s["median"] == 50.5
    assert 99 <= s["p99"] <= 100


def test_period_figure_counts_gaps():
    ticks = np.r_[np.arange(0, 0.1, 0.005), 0.1 + 0.02 + np.arange(0, 0.05, 0.005)]
    f = bench.period_figure(ticks)
    assert f["n"] == len(ticks) - 1
    assert f["gaps_over_10ms"] == 1 and f["gaps_over_2_periods"] == 1
    assert f["max"] == pytest.approx(20_000, abs=1)     # the 25 ms gap: 20 ms of error
    assert f["median"] < 1                               # the regular periods: rounding only


def test_reference_loop_runs():
    errs = bench.reference_loop(0.005, 0.05)
    assert len(errs) >= 1 and all(math.isfinite(e) and e >= 0 for e in errs)


def test_cheap_figures_structure():
    r = bench.render_ms(2)
    assert_stats(r, 2)
    assert r["image"] == "640x480"

    v = bench.vision_ms(3, 2)
    assert_stats(v["tracking"])
    assert_stats(v["detection"])
    assert v["tracking"]["n"] + v["tracking"]["lost"] + v["tracking"]["redetected"] == 3
    assert v["detection"]["n"] + v["detection"]["failed"] == 2
    assert v["tracking"]["n"] >= 1 and v["detection"]["n"] >= 1

    p = bench.plan_ms(2, seed=1)
    for mode in ("paper", "shortest"):
        assert p[mode]["n"] + p[mode]["failed"] == 2
        assert_stats(p[mode])

    m = bench.machine_info()
    assert m["cores"] >= 1 and m["python"].count(".") == 2
    assert set(m["packages"]) == {"eclipse-zenoh", "pybullet", "opencv", "numpy"}
    la = bench.load_average()
    assert all(math.isfinite(la[k]) and la[k] >= 0 for k in ("1min", "5min", "15min"))
    json.dumps({"render": r, "vision": v, "plan": p, "machine": m, "load": la})   # serialisable


def test_driver_step_figure_compares_both_drivers_in_one_run():
    f = bench.driver_step_ms(6, seed=2)
    for k in ("kinematic_step_ms", "pybullet_step_ms"):
        assert_stats(f[k], 6)
    assert math.isfinite(f["kinematic_vs_pybullet_median_ratio"]) and f["kinematic_vs_pybullet_median_ratio"] > 0
    assert f["ball_on_plate"] == {"kinematic": True, "pybullet": True}
    assert "kinematic_step_ms" in bench.FIGURES
    text = "\n".join(bench.summary_lines({"kinematic_step_ms": f}))
    assert "kinematic/pybullet step median" in text


def test_timed_returns_ms():
    out = bench.timed(lambda: sum(range(100)), 3, warmup=1)
    assert len(out) == 3 and all(math.isfinite(x) and x > 0 for x in out)


def _write(run_dir: Path, name: str, data: dict) -> None:
    (run_dir / "bench").mkdir(parents=True, exist_ok=True)
    (run_dir / "bench" / f"{name}.json").write_text(json.dumps(data))


def test_e2e_joins_the_three_timing_logs(tmp_path):
    run = bench.StackRun("realtime", tmp_path, {"status": "completed", "end_reason": "duration reached"}, 1.0,
                         False)
    # pairs stamped 0.02 k on the driver's clock, captured at 100 + 0.02 k (monotonic), published 4 ms later
    _write(tmp_path, "robot", {"clock": "realtime",
                               "frames": [[0.02 * k, 100 + 0.02 * k, 100.004 + 0.02 * k] for k in range(5)]})
    # the high level gets them 6 ms after capture, publishes setpoint seq k+1 after 8 ms of work; skips pair 2
    _write(tmp_path, "high-level", {"clock": "realtime", "frames": [
        [0.02 * k, 100.006 + 0.02 * k, 100.014 + 0.02 * k, k + 1, 100.006 + 0.02 * k] for k in (0, 1, 3, 4)]})
    # the servo receives each 1 ms later; ticks every 5 ms from 100.0005
    servo = {"clock": "realtime", "ticks": [100.0005 + 0.005 * i for i in range(40)],
             "setpoints": [[k + 1, 100.006 + 0.02 * k, 100.015 + 0.02 * k] for k in (0, 1, 3, 4)]}
    _write(tmp_path, "servo", servo)
    f = bench.e2e_figure([run])
    assert f["n"] == 4 and f["pairs_published"] == 5 and f["pairs_with_setpoint_at_servo"] == 4
    assert f["median"] == pytest.approx(15.0, abs=1e-6)
    c = f["components_median_ms"]
    assert c["render_and_publish"] == pytest.approx(4.0, abs=1e-6)
    assert c["capture_to_high_level"] == pytest.approx(6.0, abs=1e-6)
    assert c["high_level_frame"] == pytest.approx(8.0, abs=1e-6)
    assert c["high_level_to_servo"] == pytest.approx(1.0, abs=1e-6)
    assert f["to_first_servo_tick_ms"]["median"] == pytest.approx(15.5, abs=1e-6)


def test_e2e_reports_what_is_missing(tmp_path):
    run = bench.StackRun("realtime", tmp_path, {"status": "failed", "end_reason": "servo: exited"}, 1.0, False)
    f = bench.e2e_figure([run])
    assert set(f) == {"error"} and "robot" in f["error"] and "servo" in f["error"]
    assert bench.e2e_figure([]) == {"error": "no realtime run"}


def test_period_figure_segments_never_spans_two_runs():
    a = list(np.arange(0, 0.05, 0.005))
    b = list(10 + np.arange(0, 0.05, 0.005))
    f = bench.period_figure_segments([a, b])
    assert f["n"] == len(a) + len(b) - 2 and f["gaps_over_10ms"] == 0 and f["max"] < 1
    assert bench.period_figure_segments([[1.0]]) == {"n": 0}


def test_summary_lines_with_errors():
    r = {"machine": bench.machine_info(), "load_average": {"start": bench.load_average(), "end": bench.load_average()},
         "zenoh_rtt_us": {"error": "x"}, "servo_period_error_us": {"error": "blocked"},
         "servo_vs_reference_p99_ratio": {"error": "needs both"}, "render_ms_per_stereo_pair": bench.stats([1, 2]),
         "lockstep_rtf": {"pybullet": {"error": "y"}, "kinematic": {"rtf": 0.5, "sim_s": 1.0, "wall_s": 2.0}},
         "bench": {"wall_s": 1.0}}
    text = "\n".join(bench.summary_lines(r))
    assert "ERROR: blocked" in text and "lockstep rtf kinematic: 0.50" in text


@pytest.mark.parametrize("args, needle", [
    (["--bogus"], "unrecognized arguments"),
    (["--out", "/nonexistent-dir-for-bench/x.json"], "does not exist"),
    (["--out", "/tmp"], "is a directory"),
    (["--quick", "--runs", "/etc/hostname"], "not a directory"),
])
def test_cli_bad_arguments_exit_2_with_one_line(args, needle):
    r = ballplate("bench", *args)
    assert r.returncode == 2, r
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


# ------------------------------------------------------------------------------------------- issue 14 figures
def test_parse_only():
    assert bench.parse_only("highlevel_frame_ms, cpu_ms_per_sim_s") == {"highlevel_frame_ms", "cpu_ms_per_sim_s"}
    assert set(bench.FIGURES) >= {"lockstep_rtf", "realtime_under_load", *bench.REALTIME_KEYS}
    for bad in ("bogus", "", "render_ms_per_stereo_pair,nope"):
        with pytest.raises(ValueError, match="unknown figure"):
            bench.parse_only(bad)


def test_highlevel_frame_structure():
    import cv2

    before = cv2.getNumThreads()
    h = bench.highlevel_frame_ms(8)
    assert_stats(h["wall"], 8)
    assert_stats(h["cpu"], 8, positive=False)   # process_time ticks may round a frame to 0
    assert sum(p["n"] for p in h["by_phase"].values()) == 8
    assert set(h["by_phase"]) <= {"acquiring", "planning", "tracking", "settling", "correcting", "done", "stopped"}
    assert h["scenario"] == "paper-test-1" and h["image"] == "640x480" and h["opencv_threads"] == 1
    assert cv2.getNumThreads() == before          # the bench process's setting is restored
    json.dumps(h)


# a root that starts a child named like a stack process (``... service robot``) which burns 0.3 s of CPU
_TREE = (
    "import subprocess, sys\n"
    "c = subprocess.Popen([sys.executable, '-c', "
    "'import time\\ntime.sleep(2.5)\\nt = time.process_time()\\nwhile time.process_time() - t < 0.3: pass\\n"
    "time.sleep(1.0)', 'service', 'robot'])\n"
    "c.wait()\n")


def test_cpu_sampler_names_and_measures_a_process_tree():
    import sys

    root = subprocess.Popen([sys.executable, "-c", _TREE])
    sampler = bench.CpuSampler(root.pid, interval=0.05).start()
    root.wait(timeout=60)
    sampler.stop()
    names = {n for _, c in sampler.samples for n in c}
    assert {"launcher", "robot"} <= names, names
    robot = [c["robot"] for _, c in sampler.samples if "robot" in c]
    assert robot == sorted(robot)                 # cumulative CPU never decreases
    seen = [t for t, c in sampler.samples if "robot" in c]   # found within 1 s; it sleeps 2.5 s first
    t0, t1 = seen[0], seen[-1]
    f = bench.cpu_figure(sampler, (t0, t1), sim_s=1.0)
    # the child burnt 0.3 s of CPU inside the window (it sleeps before and after): ~300 ms per "sim s"
    assert 200 <= f["robot"] <= 2000, f
    assert f["total"] == pytest.approx(sum(v for k, v in f.items() if k in names and v is not None))
    assert bench.cpu_figure(sampler, (t0, t1), sim_s=0.0) == {"error": "no simulated time in the window"}
    assert "error" in bench.cpu_figure(bench.CpuSampler(root.pid), (t0, t1), sim_s=1.0)   # no samples


def test_run_outcome_reads_true_errors(tmp_path):
    assert "error" in bench.run_outcome(tmp_path)
    (tmp_path / "report.json").write_text(json.dumps({
        "status": "completed", "end_reason": "high level done at t=11.30 s",
        "metrics": {"final_position_error": 0.0031, "final_orientation_error": 0.04, "sim_time": [0.0, 11.3],
                    "max_path_deviation": 0.01}}))
    o = bench.run_outcome(tmp_path)
    assert o["final_position_error_m"] == 0.0031 and o["final_orientation_error_rad"] == 0.04
    assert o["within_5mm_0.05rad"] is True and o["sim_s"] == pytest.approx(11.3)
    (tmp_path / "report.json").write_text(json.dumps({
        "status": "failed", "end_reason": "ball left the plate", "metrics": {"final_position_error": 0.2}}))
    assert bench.run_outcome(tmp_path)["within_5mm_0.05rad"] is False


def test_summary_lines_new_figures():
    r = {"machine": bench.machine_info(), "load_average": {"start": bench.load_average(), "end": bench.load_average()},
         "highlevel_frame_ms": {"wall": bench.stats([1.0, 2.0]), "cpu": bench.stats([1.0, 1.5])},
         "cpu_ms_per_sim_s": {"scenario": "paper-test-1", "pybullet": {"robot": 500.0, "servo": 200.0,
                                                                       "high-level": 300.0, "launcher": 250.0,
                                                                       "total": 1250.0},
                              "kinematic": {"error": "skipped"}},
         "realtime_under_load": {"hogs": 2, "status": "completed", "end_reason": "done",
                                 "final_position_error_m": 0.003, "final_orientation_error_rad": 0.02},
         "bench": {"wall_s": 1.0}}
    text = "\n".join(bench.summary_lines(r))
    assert "high-level frame cpu [ms]" in text and "cpu ms per sim s pybullet: robot 500" in text
    assert "cpu ms per sim s kinematic: ERROR: skipped" in text
    assert "final error 3.0 mm, d_r 0.020 rad" in text
    assert "servo period" not in text           # figures not measured are not printed


@pytest.mark.parametrize("args, needle", [
    (["--only", "bogus"], "unknown figure bogus"),
    (["--realtime-priority", "150"], "must be 0 (off) to 99"),
    (["--cpus", "a,b"], "not a comma-separated list"),
])
def test_cli_new_options_exit_2_with_one_line(args, needle):
    r = ballplate("bench", *args)
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_cpu_figure_interpolates_and_handles_a_process_that_ends_early():
    s = bench.CpuSampler(1)
    s.samples = [(0.0, {"launcher": 0.0, "robot": 0.0, "launcher_threads/rx": 0.0}),
                 (1.0, {"launcher": 0.5, "robot": 0.2, "launcher_threads/rx": 0.1}),
                 (2.0, {"launcher": 1.0, "launcher_threads/rx": 0.2})]      # the robot exited after 1.0
    f = bench.cpu_figure(s, (0.0, 1.5), sim_s=1.5)
    assert f["launcher"] == pytest.approx(500.0) and f["robot"] is None
    assert f["launcher_threads"] == {"rx": pytest.approx(100.0)} and f["total"] == pytest.approx(500.0)
    g = bench.cpu_figure(s, (0.0, 1.5), sim_s=1.5, sim_at=lambda t: t)      # its own part of the window
    assert g["robot"] == pytest.approx(200.0) and g["total"] == pytest.approx(700.0)


def test_realtime_priority_reaches_the_servo_the_robot_and_below_them_the_high_level():
    from ballplate.commands.bench import realtime_overrides
    from services.highlevel.config import HighLevelConfig

    o = realtime_overrides(50, "1")
    assert o == {"servo": {"realtime_priority": 50, "cpu_affinity": [1]},
                 "robot": {"realtime_priority": 50, "cpu_affinity": [1]},
                 "high-level": {"realtime_priority": 40, "cpu_affinity": [1]},
                 "launcher": {"bus_priority": 50}}            # the in-process router's threads
    assert realtime_overrides(5, None)["high-level"] == {"realtime_priority": 1}
    assert realtime_overrides(0, None) is None
    assert "launcher" not in realtime_overrides(0, "1")
    assert HighLevelConfig.from_dict(o["high-level"]).realtime_priority == 40   # the high level takes the keys
    with pytest.raises(Exception, match=r"realtime_priority must be in \[0, 99\]"):
        HighLevelConfig.from_dict({"realtime_priority": 120})
