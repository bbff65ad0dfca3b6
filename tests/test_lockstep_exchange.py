"""The two lockstep exchange patterns (ballplate_runtime.lockstep): one exchange per camera frame (sense, then act
with the periods up to the next exchange) and one per control period give the same world, bit for bit.

The real stack (router, robot, servo, high level; real rendering and vision) under the ``paper`` profile, whose
image latency, jitter and drops move the pairs off the 20 ms grid, and with a vision blackout, which makes the
high level ask for frames without images (its ``wake``): both patterns must reach every period at which someone
has work, and nobody may see anything earlier or later than in the other. The frame pattern also steps an act
tick's periods as their commands arrive (before the acks): that must not change the world either."""
from __future__ import annotations

import io
import json

import pytest

from ballplate.launcher import Launcher
from ballplate.scenarios import FaultSpec, RunConfig

pytestmark = pytest.mark.e2e

CAP = 3.0     # s of simulated time


def _run(out, exchange: str):
    cfg = RunConfig.build("paper-test-1", driver="kinematic", out_dir=str(out), duration=CAP, realism="paper",
                          ball="marked", faults=[FaultSpec.parse("vision-blackout@1.2+0.15")])
    res = Launcher(cfg, overrides={"robot": {"lockstep_exchange": exchange}}, progress=io.StringIO()).run()
    assert res.status == "failed" and res.end_reason.startswith("duration cap"), res.end_reason   # the cap only
    return out


def _rows(path, t_end=CAP):
    lines = path.read_text().splitlines()
    return [ln for ln in lines[1:] if float(ln.split(",", 1)[0]) <= t_end + 1e-9]


def test_frame_and_period_exchanges_give_identical_worlds(tmp_path):
    frame, period = _run(tmp_path / "frame", "frame"), _run(tmp_path / "period", "period")
    gf, gp = _rows(frame / "ground_truth.csv"), _rows(period / "ground_truth.csv")
    assert len(gf) == round(CAP / 0.005) + 1
    assert gf == gp                                                   # the true world, every 5 ms row
    ef, ep = _rows(frame / "estimates.csv"), _rows(period / "estimates.csv")
    assert len(ef) > 100 and ef == ep                                 # what the high level believed, every frame
    # the ball was being moved: the comparison is of a controlled run, not of a resting ball
    first, last = gf[0].split(","), gf[-1].split(",")
    assert abs(float(first[1]) - float(last[1])) + abs(float(first[2]) - float(last[2])) > 0.005
    # and the frame pattern did what it is for: about one exchange per camera frame instead of one per period
    stats = {p: json.loads((d / "stats" / "robot.json").read_text()) for p, d in (("frame", frame), ("period", period))}
    ex = stats["frame"]["exchanges"]
    assert 0.9 * CAP * 50 <= ex <= 1.3 * CAP * 50, ex
    assert stats["period"]["exchanges"] == 0
    # and the act stage was pipelined: periods stepped on their command's arrival, before the servo's ack
    # (how many depends on the machine's scheduling, not the world: the rows above are identical)
    assert stats["frame"]["stepped_before_acks"] > 0 and stats["period"]["stepped_before_acks"] == 0
    # the blackout was a blackout (frames without images ran in both, at the same times: the estimates agree)
    rep = json.loads((frame / "report.json").read_text())
    assert rep["status"] == "failed"
