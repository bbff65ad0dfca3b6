"""The robot process: one :class:`~hil_sim.driver.RobotDriver` behind the bus keys (``ballplate service robot``,
``python -m hil_sim.robot_process --config FILE``).

This module only puts the parts together (:mod:`hil_sim.process`): the config (:mod:`~hil_sim.process.config`)
names the driver (:mod:`hil_sim.driver_loader`), :class:`~hil_sim.process.loop.RobotLoop` runs it period by
period (lockstep or realtime, safe state) and reaches the outside only through its I/O seam
(:mod:`~hil_sim.process.io`): ``ballplate sim`` runs the loop without Zenoh (:func:`run_local`), the bus-facing
process with :class:`~hil_sim.process.io.ZenohIO` (:func:`run_process`).
"""
from __future__ import annotations

import argparse
import logging
import threading

from ballplate_runtime.realtime import apply_scheduling, end_gc, pace_gc, single_thread_opencv
from hil_sim.process.config import RobotProcessConfig
from hil_sim.process.io import LoopIO, ZenohIO
from hil_sim.process.loop import RobotLoop
from hil_sim.process.stats import LoopStats

log = logging.getLogger("ballplate.robot")


def run_process(config: RobotProcessConfig, stop: threading.Event | None = None) -> int:
    """The bus-facing robot process (exit status)."""
    from ballplate_runtime.bus import BusConfig, Node

    bus = BusConfig.from_env(**config.bus)
    driver = config.make_driver()
    node = Node(config.name, bus, logger=log)
    try:
        node.open()
    except ConnectionError as exc:
        log.error("%s", exc)
        return 1
    try:
        stop = stop or threading.Event()
        io = ZenohIO(config, node, stop)
        loop = RobotLoop(driver, config, io, stop)
        io.latched.counters = lambda: {
            "periods": loop.stats.periods, "frames": loop.stats.frames, "commands": loop.stats.commands,
            "refused": loop.stats.refused, "stalls": loop.stats.stalls, "time": driver.now(),
            "holds": getattr(driver, "hold_count", 0), "clamped": getattr(driver, "clamp_count", 0),
            **({"participants": len(io.master.participants), "participants_dropped": len(io.master.dropped),
                "acks_rejected": io.master.acks_rejected, "acks_late": io.master.acks_late}
               if io.master is not None else {})}
        single_thread_opencv(log)
        apply_scheduling(log, "robot", priority=config.realtime_priority, cpus=config.cpu_affinity,
                         clock=config.clock)
        pace_gc(log, every=int(round(1 / config.period)), full_every=int(round(60 / config.period)))
        try:
            status = loop.run()
        finally:
            end_gc()
        s = loop.stats
        log.info("stopped at t=%.3f s: %d periods, %d frames, %d commands (%d refused, %d clamped), "
                 "realtime factor %.2f (physics %.2f ms/period, render %.2f ms/frame), %d stall(s)%s%s",
                 s.sim_time, s.periods, s.frames, s.commands, s.refused, driver.clamp_count, s.realtime_factor,
                 1e3 * s.step_time / max(s.periods, 1), 1e3 * s.capture_time / max(s.frames, 1), s.stalls,
                 "" if (age := s.command_age_summary()) is None else
                 f"; newest command {age['median_ms']:.1f} ms old at each period (median, p99 {age['p99_ms']:.1f},"
                 f" max {age['max_ms']:.1f}), {s.extrapolated} period(s) extrapolated beyond it",
                 f", dropped participants: {io.master.dropped}" if io.master is not None and io.master.dropped else "")
        if config.stats_file:
            from ballplate_runtime.stats import write_stats

            write_stats(config.stats_file, node, sim_time=s.sim_time, periods=s.periods, frames=s.frames,
                        exchanges=s.exchanges, stepped_before_acks=s.stepped_before_acks, commands=s.commands,
                        commands_extrapolated=s.extrapolated,
                        command_age=s.command_age_summary(),
                        stalls=s.stalls, wall_time=s.wall_time, image_blackouts=loop.blackouts.summary(),
                        image_link=loop.image_link.summary() if loop.image_link is not None else None,
                        dropped_participants=[list(d) for d in (io.master.dropped if io.master else [])],
                        safe_states=s.safe_states, router_losses=node.router_losses,
                        peak_joint_speed=s.peak_joint_speed, peak_joint_effort=s.peak_joint_effort,
                        joint_speed_limit=driver.limits.velocity.tolist(),
                        joint_effort_limit=driver.limits.effort.tolist())
        return status
    finally:
        node.close()


def run_local(config: RobotProcessConfig, stop: threading.Event | None = None) -> tuple[int, LoopStats]:
    """The loop without any bus (``ballplate sim``): free-running lockstep with no participants."""
    driver = config.make_driver()
    loop = RobotLoop(driver, config, LoopIO(), stop)
    status = loop.run()
    return status, loop.stats


Config = RobotProcessConfig   # the entry shape of every process (ballplate service): Config.from_dict, then run


def run(config: RobotProcessConfig) -> int:
    """The robot process until SIGINT/SIGTERM or its duration (exit status)."""
    from ballplate_runtime.bus import setup_logging, stop_on_signals

    setup_logging(config.name)
    return run_process(config, stop_on_signals())


def main(config_path: str | None = None) -> int:
    """``python -m hil_sim.robot_process --config FILE`` (``ballplate service robot`` without the CLI)."""
    if config_path is None:
        ap = argparse.ArgumentParser(prog="hil_sim.robot_process")
        ap.add_argument("--config", required=True)
        config_path = ap.parse_args().config
    return run(Config.load(config_path))


if __name__ == "__main__":
    raise SystemExit(main())
