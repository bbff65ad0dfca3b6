"""The paper's Test 1 on the full stack with every process on its own "host" (issue #6).

Router, robot (pybullet driver), servo and high level each run in their own network namespace, joined to the
router's by veth pairs (:mod:`ballplate.lab.netns`, :mod:`ballplate.lab.netns_run`), lockstep clock, MTU 1500, segment
offload off (one packet per MTU-sized frame). Three runs:

- baseline: no impairment (the reference for the effects printed by the other two);
- (a) 2 % packet loss on the image link, robot -> router (nftables rule in the router's namespace);
- (b) 10 ms one-way delay between the high level and the router (the delay proxy in the high level's
  namespace; the high level connects to it).

Each must complete Test 1 to its targets (final position error <= 5 mm, final orientation error <= 0.05 rad,
max distance from the planned path <= 10 mm, ball on the plate) and show that the impairment was real: the
loss rule's nft counter dropped packets at ~2 %, the images crossed the links (bytes counted by nft rules, no
shared-memory bypass), and in (b) the high level's traffic went through the proxy. Timing is never asserted
as a deadline; the only timing check is a lower bound (every lockstep tick waits for the high level's ack,
which crosses the 10 ms proxy twice).

Measured figures are printed (``NETNS-TEST1 {...}``, run with ``-s`` to see them) and written to
``<run_dir>/netns.json``; set ``BALLPLATE_NETNS_RUNS=DIR`` to keep the run directories (default: pytest's
tmp dir). Each run takes 1-2 min of both cores.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from ballplate.lab import netns
from ballplate.launcher import log_tail
from ballplate.lab.netns_run import run, summary
from ballplate.scenarios import RunConfig

pytestmark = [pytest.mark.netns, pytest.mark.e2e, pytest.mark.slow]

DRIVER = "pybullet"
MTU = 1500
LOSS_PERCENT = 2.0
DELAY_MS = 10.0
# Test 1's targets
MAX_POSITION_ERROR = 0.005      # m
MAX_ORIENTATION_ERROR = 0.05    # rad
MAX_PATH_DEVIATION = 0.010      # m

RESULTS: dict[str, dict] = {}   # name -> summary, for the effects relative to the baseline
DETERMINISM_TOL = 1e-6          # m / rad; lockstep runs of the same code have been bit-identical so far
CRITERIA = ("final_position_error", "final_orientation_error", "max_path_deviation")


def _require(nft: bool) -> None:
    reason = netns.unavailable_reason(nft=nft)
    if reason:
        pytest.skip(reason)


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory) -> Path:
    base = os.environ.get("BALLPLATE_NETNS_RUNS")
    if base:
        Path(base).mkdir(parents=True, exist_ok=True)
        return Path(base)
    return tmp_path_factory.mktemp("netns-runs")


def _fresh(runs_dir: Path, name: str) -> Path:
    d = runs_dir / name
    n = 1
    while d.exists():
        n += 1
        d = runs_dir / f"{name}-{n}"
    return d


def _leftovers(prefix: str) -> list[str]:
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split("\n")
    names = [l.split()[0] for l in listing if l.strip() and l.split()[0].startswith(prefix + "-")]
    return names + [str(p) for p in Path("/dev/shm").glob(f"{prefix}-*")]


def _run_test1(runs_dir: Path, name: str, **impair) -> dict:
    cfg = RunConfig.build("paper-test-1", driver=DRIVER, out_dir=str(_fresh(runs_dir, name)))
    res = run(cfg, mtu=MTU, timeout=600, **impair)
    net = res["network"]
    prefix = net["topology"]["prefix"]
    assert not _leftovers(prefix), f"namespaces / shm dirs left behind: {_leftovers(prefix)}"
    s = summary(res["report"])
    s.update(run_dir=str(res["run_dir"]), driver=DRIVER, status=res["report"].get("status"),
             end_reason=res["report"].get("end_reason"), launcher_wall_time=net.get("launcher_wall_time"),
             robot=net.get("robot"), image_bytes=net.get("image_bytes"),
             link_bytes={k: {d: v[d]["bytes"] for d in v} for k, v in net.get("links", {}).items()})
    if net.get("delay_proxy"):
        s["delay_proxy"] = net["delay_proxy"]
    base = RESULTS.get("baseline")
    if base and name != "baseline":
        s["vs_baseline"] = {
            "wall_time_ratio": (s["wall_time"] / base["wall_time"]) if s.get("wall_time") and base.get("wall_time")
            else None,
            **{f"delta_{k}": (s[k] - base[k]) if s.get(k) is not None and base.get(k) is not None else None
               for k in CRITERIA}}
    RESULTS[name] = s
    print(f"\nNETNS-TEST1 {name} " + json.dumps(s, default=str))
    (Path(res["run_dir"]) / "netns_test_summary.json").write_text(json.dumps(s, indent=2, default=str) + "\n")
    return res


def _check_same_as_baseline(name: str) -> None:
    """Lockstep: loss and delay change when messages arrive, never what the processes compute (participants
    use only outputs stamped before the current tick), so the metrics equal the baseline's. Checked when the
    baseline ran in this session."""
    base = RESULTS.get("baseline")
    if base is None:
        print(f"NETNS-TEST1 {name}: no baseline in this session, determinism not compared")
        return
    s = RESULTS[name]
    for k in CRITERIA:
        assert abs(s[k] - base[k]) <= DETERMINISM_TOL, (k, s[k], base[k])


def _check_completed_to_targets(res: dict) -> None:
    rep = res["report"]
    run_dir = Path(res["run_dir"])
    logs = "\n".join(f"--- {p.name}\n{log_tail(p, 10)}" for p in sorted((run_dir / "logs").glob("*.log")))
    assert res["exit_code"] == 0 and rep.get("status") == "completed", \
        f"run {run_dir} did not complete: {rep.get('status')} / {rep.get('end_reason')}\n{logs}"
    assert "high level done" in rep.get("end_reason", ""), f"ended without the maneuver done: {rep.get('end_reason')}"
    m = rep["metrics"]
    assert m["final_position_error"] <= MAX_POSITION_ERROR, m
    assert m["final_orientation_error"] <= MAX_ORIENTATION_ERROR, m
    assert m["max_path_deviation"] <= MAX_PATH_DEVIATION, m
    assert m["ball_on_plate"] is True, m


def _check_images_crossed_the_links(net: dict) -> None:
    """Every stereo pair went robot -> router -> high level over the veth links (nft byte counters), not
    through shared memory."""
    assert net["robot"].get("frames", 0) > 0, net["robot"]
    img = net["image_bytes"]
    assert net["links"]["robot"]["to_router"]["bytes"] >= img, (net["links"]["robot"], img)
    assert net["links"]["highlevel"]["from_router"]["bytes"] >= img, (net["links"]["highlevel"], img)


def test_test1_across_namespaces_baseline(runs_dir):
    """No impairment: the reference run (the same four namespaces, MTU, offload)."""
    _require(nft=False)
    res = _run_test1(runs_dir, "baseline")
    _check_completed_to_targets(res)
    _check_images_crossed_the_links(res["network"])
    assert res["network"]["topology"]["loss"] == [] and res["network"]["topology"]["delay_proxies"] == []


def test_test1_with_2_percent_loss_on_the_image_link(runs_dir):
    _require(nft=True)
    res = _run_test1(runs_dir, "loss2", loss=LOSS_PERCENT, loss_link="robot")
    _check_completed_to_targets(res)
    net = res["network"]
    _check_images_crossed_the_links(net)
    assert [r["percent"] for r in net["topology"]["loss"]] == [LOSS_PERCENT]
    # the rule really dropped packets, at the rate asked for (hundreds of thousands of packets: tight)
    assert net["loss_drops"] > 0, net
    assert net["loss_offered_packets"] > 10_000, net
    assert 0.01 <= net["loss_rate"] <= 0.03, net
    _check_same_as_baseline("loss2")


def test_test1_with_10ms_delay_to_the_high_level(runs_dir):
    _require(nft=False)
    res = _run_test1(runs_dir, "delay10", delay_ms=DELAY_MS, delay_host="highlevel")
    _check_completed_to_targets(res)
    net = res["network"]
    _check_images_crossed_the_links(net)
    assert net["connect"]["highlevel"] == "tcp/127.0.0.1:7447"   # the proxy in its own namespace
    assert [p["delay_ms"] for p in net["topology"]["delay_proxies"]] == [DELAY_MS]
    assert net["delay_proxy_exit"] == 0
    px = net["delay_proxy"]
    # the high level's whole session went through the proxy: every image reached it that way. (The readiness
    # probe of start_delay_proxy connects before the router listens: that one shows as a failed connect.)
    assert px["connections"] >= 1, px
    assert px["bytes_down"] >= net["image_bytes"], (px, net["image_bytes"])
    # lower bound, not a deadline: each lockstep tick waits for the high level's ack, which crosses the proxy
    # twice (tick in, ack out), so the run cannot take less than ticks x 2 x delay (a frame exchange is two
    # ticks, a sense and an act, both acked by the high level)
    ticks = 2 * net["robot"]["exchanges"]
    assert ticks >= net["robot"]["periods"] / 4 * 2 * 0.9, net["robot"]
    assert net["launcher_wall_time"] >= ticks * 2 * DELAY_MS / 1000.0, (net["launcher_wall_time"], ticks)
    _check_same_as_baseline("delay10")
