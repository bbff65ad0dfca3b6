"""A scenario with every process of the stack on its own "host" (network namespace), with optional packet loss on
one link and added delay on another (issue #6).

Wiring (:mod:`ballplate.lab.netns`)::

    host namespace: run()  -- Topology, nft loss/counter rules, delay proxy, reads the counters at the end
      router ns:  python -m ballplate.lab.netns_run inner SPEC   (the ordinary Launcher: Zenoh router listening on
                  tcp/0.0.0.0:PORT, its own bus node: progress, end detection, optional recorder, report.json)
        robot ns:     ip netns exec ... env BALLPLATE_ZENOH_CONNECT=tcp/10.201.1.1:PORT  python ... service robot
        servo ns:     ip netns exec ... env BALLPLATE_ZENOH_CONNECT=tcp/10.201.2.1:PORT  python ... service servo
        highlevel ns: ip netns exec ... env BALLPLATE_ZENOH_CONNECT=tcp/10.201.3.1:PORT  (or the delay proxy,
                      tcp/127.0.0.1:PORT in the same namespace)   python ... service high-level

The launcher runs inside the router's namespace because the host namespace cannot reach the topology. It is
the unchanged :class:`~ballplate.launcher.Launcher`: process configs come from
:meth:`~ballplate.scenarios.RunConfig.process_configs`, the report from :mod:`ballplate.report`. The only
hooks are ``Launcher(router_listen=...)`` and ``ChildSpec.prefix`` (each child's argv is prefixed with
:meth:`Topology.command`, which puts it in its namespace with a private ``/dev/shm``, plus ``env`` for its
own router endpoint). The inner launcher is started with plain ``ip netns exec`` (no private /dev/shm), so
it sees the host's ``/dev/shm/<ns>.shm`` directories that the children's prefixes bind-mount.

After the run, ``<run_dir>/netns.json`` (and a ``network`` section added to ``report.json``) records the
topology (:meth:`Topology.describe`: MTU, offload, rules, proxies), the loss rule's nft drop counter, the
packets and bytes offered on every link in each direction (count-only nft rules), the delay proxy's byte
counts, the robot's frame count, and the wall times.

Command line (root)::

    python -m ballplate.lab.netns_run --scenario paper-test-1 --driver pybullet --loss 2 --out /tmp/t1-loss
    python -m ballplate.lab.netns_run --delay-ms 10 --out /tmp/t1-delay
"""
from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from . import netns
from ..scenarios import RunConfig

log = logging.getLogger("ballplate.lab.netns_run")

HOSTS: dict[str, str] = {"robot": "robot", "servo": "servo", "high-level": "highlevel"}   # child -> namespace
NAMES = ["router", *HOSTS.values()]
DEFAULT_PORT = 7447

_ROBOT_STOP_RE = re.compile(r"stopped at t=([0-9.]+) s: (\d+) periods, (\d+) frames.*?realtime factor ([0-9.]+)")
_PROXY_STOP_RE = re.compile(r"stopped: (\d+) connections, (\d+) B up, (\d+) B down, (\d+) failed")


# ------------------------------------------------------------------------------------------- inside the router ns
def _inner(spec_path: str) -> int:
    """The launcher, in the router's namespace: children get their namespace prefixes."""
    from ..launcher import Launcher, summary_lines

    spec = json.loads(Path(spec_path).read_text())
    prefixes: dict[str, list[str]] = spec["prefix"]

    class NetnsLauncher(Launcher):
        def child_specs(self):
            specs = super().child_specs()
            for s in specs:
                s.prefix = prefixes[s.name]
            return specs

    cfg = RunConfig.from_dict(spec["run_config"])
    res = NetnsLauncher(cfg, record=bool(spec.get("record", False)), router_listen=spec["listen"],
                        progress=sys.stdout, tty=False).run()
    for line in summary_lines(res):
        print(line, flush=True)
    if res.error:
        print(res.error, flush=True)
    return res.exit_code


# ------------------------------------------------------------------------------------------- host side
def _robot_stats(run_dir: Path) -> dict[str, Any]:
    try:
        text = (run_dir / "logs" / "robot.log").read_text(errors="replace")
    except FileNotFoundError:
        return {}
    m = None
    for m in _ROBOT_STOP_RE.finditer(text):
        pass
    if m is None:
        return {}
    out = {"sim_time": float(m[1]), "periods": int(m[2]), "frames": int(m[3]), "realtime_factor": float(m[4])}
    try:   # the lockstep frame exchanges it ran (its stats file)
        out["exchanges"] = int(json.loads((run_dir / "stats" / "robot.json").read_text()).get("exchanges", 0))
    except (OSError, ValueError, TypeError):
        pass
    return out


def _proxy_stats(path: Path) -> dict[str, Any]:
    try:
        m = _PROXY_STOP_RE.search(path.read_text(errors="replace"))
    except FileNotFoundError:
        return {}
    if not m:
        return {}
    return {"connections": int(m[1]), "bytes_up": int(m[2]), "bytes_down": int(m[3]), "failed_connects": int(m[4])}


def image_bytes(cfg: RunConfig, frames: int) -> int:
    """Pixel bytes of ``frames`` stereo pairs at the robot's camera size (what must cross the image link)."""
    from hil_sim.process.config import RobotProcessConfig

    rc = RobotProcessConfig.from_dict(cfg.robot_config(""))
    rig = rc.station.stereo_rig()
    return 2 * rig.width * rig.height * frames


def run(cfg: RunConfig, *, loss: float | None = None, loss_link: str = "robot", delay_ms: float | None = None,
        delay_host: str = "highlevel", mtu: int = 1500, segment_offload: bool = False, port: int = DEFAULT_PORT,
        record: bool = False, timeout: float = 900.0) -> dict[str, Any]:
    """Run ``cfg`` across four namespaces; returns ``{"report": report.json, "network": ..., "exit_code",
    "run_dir"}``. ``loss``: percent dropped of the TCP traffic from ``loss_link`` arriving at the router (its
    Zenoh connection, ``dport=port``); ``delay_ms``: one-way delay added (each direction) between
    ``delay_host`` and the router by a proxy in ``delay_host``'s namespace. Needs root (see
    :func:`ballplate.lab.netns.unavailable_reason`). ``timeout``: wall s before the run is stopped (SIGTERM: the
    launcher still completes its records)."""
    from ..launcher import default_run_dir
    from .netns import Topology

    run_dir = Path(cfg.out_dir) if cfg.out_dir else default_run_dir(cfg.scenario)
    cfg = cfg.with_(out_dir=str(run_dir.resolve()))
    run_dir = Path(cfg.out_dir)
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    wall0 = time.monotonic()
    net: dict[str, Any] = {"loss_percent": loss, "loss_link": loss_link if loss else None,
                           "delay_ms": delay_ms, "delay_host": delay_host if delay_ms else None}
    leaves = list(HOSTS.values())
    with Topology(NAMES, mtu=mtu, segment_offload=segment_offload) as topo:
        # count-only rules (inserted at the head of each chain: they see what a loss rule then drops)
        up = {leaf: topo.add_counter("router", peer=leaf, dport=port) for leaf in leaves}     # leaf -> router
        down = {leaf: topo.add_counter(leaf, peer="router", sport=port) for leaf in leaves}   # router -> leaf
        rule = topo.add_loss("router", loss, peer=loss_link, dport=port) if loss else None
        proxy = None
        proxy_log = run_dir / "logs" / "delay_proxy.log"
        if delay_ms:
            with proxy_log.open("ab") as f:
                proxy = topo.start_delay_proxy(delay_host, port, topo.router_addr(delay_host, port), delay_ms,
                                               log_file=f)
        connect = {leaf: topo.endpoint(leaf, port) for leaf in leaves}
        if proxy is not None:
            connect[delay_host] = proxy.endpoint
        spec = {"run_config": cfg.as_dict(), "listen": f"tcp/0.0.0.0:{port}", "record": record,
                "prefix": {child: topo.command(ns, ["env", f"BALLPLATE_ZENOH_CONNECT={connect[ns]}"])
                           for child, ns in HOSTS.items()}}
        (run_dir / "config").mkdir(exist_ok=True)
        spec_path = run_dir / "config" / "netns_run.json"
        spec_path.write_text(json.dumps(spec, indent=2) + "\n")
        net["topology"] = topo.describe()
        net["connect"] = connect
        log.info("netns run %s: topology %s, loss %s, delay %s", run_dir, topo.prefix, loss, delay_ms)
        t_run = time.monotonic()
        # plain `ip netns exec` (no private /dev/shm): the children's prefixes bind-mount host /dev/shm dirs
        argv = ["ip", "netns", "exec", topo.ns("router"), sys.executable, "-m", "ballplate.lab.netns_run", "inner",
                str(spec_path)]
        env = dict(os.environ, PYTHONUNBUFFERED="1", PATH=netns.system_path())
        with (run_dir / "logs" / "netns_launcher.log").open("ab") as out:
            inner = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env)
            try:
                code = inner.wait(timeout)
            except subprocess.TimeoutExpired:
                log.error("netns run exceeded %.0f s: SIGTERM", timeout)
                net["timed_out"] = True
                inner.send_signal(signal.SIGTERM)
                try:
                    code = inner.wait(60)
                except subprocess.TimeoutExpired:
                    inner.kill()
                    code = inner.wait()
            except BaseException:
                inner.send_signal(signal.SIGTERM)
                try:
                    inner.wait(30)
                except subprocess.TimeoutExpired:
                    inner.kill()
                raise
        net["launcher_wall_time"] = time.monotonic() - t_run
        if rule is not None:
            net["loss_drops"] = rule.dropped()
        net["links"] = {leaf: {"to_router": {"packets": up[leaf].packets(), "bytes": up[leaf].bytes()},
                               "from_router": {"packets": down[leaf].packets(), "bytes": down[leaf].bytes()}}
                        for leaf in leaves}
        if rule is not None:
            offered = net["links"][loss_link]["to_router"]["packets"]
            net["loss_offered_packets"] = offered
            net["loss_rate"] = net["loss_drops"] / offered if offered else None
        if proxy is not None:
            net["delay_proxy_exit"] = proxy.stop()
    if proxy is not None:
        net["delay_proxy"] = _proxy_stats(proxy_log)
    net["total_wall_time"] = time.monotonic() - wall0
    net["robot"] = _robot_stats(run_dir)
    if net["robot"].get("frames"):
        net["image_bytes"] = image_bytes(cfg, net["robot"]["frames"])
    try:
        rep = json.loads((run_dir / "report.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError) as exc:
        rep = {"status": "failed", "end_reason": f"no report.json: {exc}", "metrics": {}}
    else:
        rep["network"] = net
        tmp = run_dir / "report.json.tmp"
        tmp.write_text(json.dumps(rep, indent=2) + "\n")
        tmp.replace(run_dir / "report.json")
    (run_dir / "netns.json").write_text(json.dumps(
        {"network": net, "status": rep.get("status"), "end_reason": rep.get("end_reason"),
         "wall_time": rep.get("wall_time"), "metrics": summary(rep)}, indent=2) + "\n")
    return {"run_dir": run_dir, "exit_code": code, "report": rep, "network": net}


def summary(rep: dict[str, Any]) -> dict[str, Any]:
    """The figures worth quoting from a report: Test 1's criteria, wall time, and the network's."""
    m = rep.get("metrics", {})
    out = {k: m.get(k) for k in ("final_position_error", "final_orientation_error", "max_path_deviation",
                                 "ball_on_plate", "sim_time")}
    out["wall_time"] = rep.get("wall_time")
    net = rep.get("network") or {}
    for k in ("loss_percent", "loss_drops", "loss_offered_packets", "loss_rate", "delay_ms"):
        if net.get(k) is not None:
            out[k] = net[k]
    if net.get("topology"):
        out["mtu"] = net["topology"]["mtu"]
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["inner"]:
        if len(argv) != 2:
            sys.stderr.write("usage: python -m ballplate.lab.netns_run inner SPEC.json\n")
            return 2
        return _inner(argv[1])
    from ..cli import OneLineParser, UserError, join_negative_values
    from ..commands.run import add_stack_arguments, config_from_args

    ap = OneLineParser(prog="python -m ballplate.lab.netns_run",
                       description="Run a scenario with the router, robot, servo and high level each in its own "
                                   "network namespace, optionally with packet loss and delay (needs root).")
    add_stack_arguments(ap)
    ap.add_argument("--loss", type=float, metavar="PCT", help="drop PCT %% of LINK's packets into the router")
    ap.add_argument("--loss-link", default="robot", choices=list(HOSTS.values()), help="default robot (images)")
    ap.add_argument("--delay-ms", type=float, metavar="MS", help="one-way delay between DELAY_HOST and the router")
    ap.add_argument("--delay-host", default="highlevel", choices=list(HOSTS.values()), help="default highlevel")
    ap.add_argument("--mtu", type=int, default=1500, help="MTU of every link (default 1500)")
    ap.add_argument("--record", action="store_true", help="also write recording.rrd (costs CPU)")
    ap.add_argument("--timeout", type=float, default=900.0, help="wall s before the run is stopped")
    args = ap.parse_args(join_negative_values(argv))
    from .netns import unavailable_reason

    reason = unavailable_reason(nft=bool(args.loss))
    if reason:
        sys.stderr.write(f"netns_run: {reason}\n")
        return 2
    try:
        cfg = config_from_args(args)
    except UserError as exc:
        sys.stderr.write(f"netns_run: {exc}\n")
        return 2
    from ballplate_runtime.logs import LOG_DATEFMT, log_format, log_level

    logging.basicConfig(level=log_level(), format=log_format("netns-run"), datefmt=LOG_DATEFMT)
    res = run(cfg, loss=args.loss, loss_link=args.loss_link, delay_ms=args.delay_ms, delay_host=args.delay_host,
              mtu=args.mtu, record=args.record, timeout=args.timeout)
    print(json.dumps({"run_dir": str(res["run_dir"]), "status": res["report"].get("status"),
                      "end_reason": res["report"].get("end_reason"), **summary(res["report"])}, indent=2))
    return int(res["exit_code"])


if __name__ == "__main__":
    raise SystemExit(main())
