"""The loop's I/O seam: what :class:`~hil_sim.process.loop.RobotLoop` publishes (lifecycle, calibration, joint
state, images, ground truth), the clock it ticks, the commands it applies and whether the bus is there.
:class:`LoopIO` is the seam without a bus (``ballplate sim``, tests); :class:`ZenohIO` is the bus side."""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

from ballplate_common import messages as msgs
from hil_sim.process.config import RobotProcessConfig

log = logging.getLogger("ballplate.robot")


class LoopIO:
    """Where the loop's outputs go and its commands come from. The base class is the Zenoh-free one."""

    def lifecycle(self, driver_msg: msgs.LifecycleState | None, node_msg: msgs.LifecycleState) -> None:
        pass

    def calibration(self, msg: msgs.StereoCalibrationMsg) -> None:
        pass

    def arm_description(self, msg: msgs.ArmDescriptionMsg | None) -> None:
        """The driver's arm, once configured (None: the driver does not describe it)."""

    def joint_state(self, msg: msgs.JointState) -> None:
        pass

    def images(self, msg: msgs.StereoImagePair) -> None:
        pass

    def ground_truth(self, msg: msgs.GroundTruth) -> None:
        pass

    def start(self) -> None:
        """Called once before the first period (lockstep: wait for the required participants)."""

    def tick(self, seq: int, t: float, period: float, stage: msgs.TickStage = "all",
             stamps: list[float] | None = None) -> float | None:
        """The clock: between publishing t_k's state and applying commands (lockstep: tick + acks). Returns
        the earliest ``wake`` the participants asked for (None: none)."""
        return None

    def begin_tick(self, seq: int, t: float, period: float, stage: msgs.TickStage,
                   stamps: list[float]) -> None:
        """Lockstep: publish a tick and return at once; :meth:`await_command` and :meth:`finish_tick` collect
        its acks. An act tick's periods can then be stepped as their commands arrive, while the servo computes
        the next ones (the same commands as after the acks: the servo computes them all from what it had)."""
        self.tick(seq, t, period, stage, stamps)

    def await_command(self, t: float) -> bool:
        """Lockstep, in an exchange begun with :meth:`begin_tick`: return once the command of the period at ``t``
        (one stamped at ``t`` or later) arrived, or every participant acked (then all its commands are in).
        True: it returned on the command, before the acks."""
        return False

    def finish_tick(self) -> None:
        """Wait for the acks of the tick begun with :meth:`begin_tick`, if any are still due."""

    def abandon_tick(self) -> None:
        """Forget the tick begun with :meth:`begin_tick` (the bus is lost: its acks may never come)."""

    def take_commands(self, upto: float | None = None) -> list[msgs.JointCommand]:
        """The commands received and not taken yet, in arrival order (``upto`` given: those stamped at or
        before it; later ones stay queued for their periods)."""
        return []

    def latest_command(self, upto: float | None = None) -> msgs.JointCommand | None:
        """The command to apply now: the newest of :meth:`take_commands` (older ones are superseded, as on a
        real servo bus)."""
        cmds = self.take_commands(upto)
        return cmds[-1] if cmds else None

    def discard_commands(self) -> None:
        """Forget the commands received and not applied (the loop leaves its safe state: they are stale)."""

    def bus_fault(self) -> str | None:
        """Why the controllers cannot reach this process now (the router lost; lockstep: no participant
        left), or None. While it is not None the loop is in its safe state (see RobotLoop)."""
        return None

    def close(self) -> None:
        pass


class ZenohIO(LoopIO):
    """The bus side: typed publishers on the keys of ballplate_common.keys, the lockstep master, commands."""

    def __init__(self, config: RobotProcessConfig, node: Any, stop: threading.Event | None = None):
        from ballplate_common import keys

        self.cfg, self.node = config, node
        self._stop = stop or threading.Event()
        self.keys = keys
        block = config.clock == "lockstep"   # lockstep never drops; realtime drops stale images under congestion
        self._js = node.publisher(keys.JOINT_STATE)
        self._img = node.publisher(keys.STEREO_IMAGES, block=block)
        self._cal = node.publisher(keys.STEREO_CALIBRATION)
        self._rl = node.publisher(keys.ROBOT_LIFECYCLE)
        self._nl = node.publisher(keys.NODE_LIFECYCLE, node=config.name)
        self._gt = node.publisher(keys.GROUND_TRUTH)
        self._calibration: msgs.StereoCalibrationMsg | None = None
        node.serve(keys.STEREO_CALIBRATION, lambda: self._calibration)
        self._arm_pub = node.publisher(keys.ARM_DESCRIPTION)
        self._arm: msgs.ArmDescriptionMsg | None = None
        node.serve(keys.ARM_DESCRIPTION, lambda: self._arm)
        from ballplate_runtime.status import LatchedStatus

        self.latched = LatchedStatus(node, config.name, config.clock)   # `ballplate status`; counters: run()
        self._cmd_lock = threading.Lock()
        self._commands: list[msgs.JointCommand] = []   # received, not yet applied (a frame exchange: several)
        node.subscribe(keys.JOINT_COMMAND, self._on_command)
        self.master = None
        self._pending_tick: Any = None     # lockstep: the act tick begun and not fully acked (begin_tick)
        self._had_participants = False
        if config.clock == "lockstep":
            from ballplate_runtime.lockstep import LockstepMaster

            self.master = LockstepMaster(node, stall_timeout=config.stall_timeout, stop=stop,
                                         join_timeout=config.join_timeout, abort=lambda: not node.router_ok)

    def _on_command(self, ev: Any) -> None:   # Zenoh thread
        with self._cmd_lock:
            self._commands.append(ev.msg)
            if len(self._commands) > 256:     # nobody takes them (a hold): keep the newest
                del self._commands[:-64]
        if self._pending_tick is not None and self.master is not None:
            self.master.poke()                # the loop may be waiting for this one (await_command)

    def discard_commands(self) -> None:
        with self._cmd_lock:
            self._commands.clear()

    def bus_fault(self) -> str | None:
        if not self.node.router_ok:
            return f"Zenoh router lost ({', '.join(self.node.bus.connect)})"
        if self.master is not None:
            live = self.master.participants
            if live:
                self._had_participants = True
            if self._had_participants and not live:
                return "no lockstep participant left"
            missing = set(self.cfg.required_participants) - live
            if self._had_participants and missing and self.node.router_losses:
                # after a router loss: until every required participant is back (their tokens return with the
                # router); a participant lost otherwise is dropped and the clock goes on without it
                return f"waiting for {', '.join(sorted(missing))} after the router came back"
        return None

    def lifecycle(self, driver_msg: msgs.LifecycleState | None, node_msg: msgs.LifecycleState) -> None:
        self.latched.set(node_msg.state, node_msg.detail, node_msg.stamp)
        if driver_msg is not None:
            self._rl.put(driver_msg)
        self._nl.put(node_msg)

    def calibration(self, msg: msgs.StereoCalibrationMsg) -> None:
        self._calibration = msg
        self._cal.put(msg)

    def arm_description(self, msg: msgs.ArmDescriptionMsg | None) -> None:
        if msg is None:
            log.warning("the driver does not describe its arm: the services need arm_source \"station\"")
            return
        self._arm = msg
        self._arm_pub.put(msg)
        log.info("arm: %s, %d joints, plate on %s, centre %s", msg.robot, len(msg.joint_names), msg.ee_link,
                 [round(v, 4) for v in msg.plate_center])

    def joint_state(self, msg: msgs.JointState) -> None:
        self._js.put(msg)

    def images(self, msg: msgs.StereoImagePair) -> None:
        self._img.put(msg)

    def ground_truth(self, msg: msgs.GroundTruth) -> None:
        self._gt.put(msg)

    def start(self) -> None:
        if self.master is not None and self.cfg.required_participants:
            log.info("waiting up to %.0f s for lockstep participants: %s", self.cfg.participant_timeout,
                     ", ".join(self.cfg.required_participants))
            self.master.wait_for(list(self.cfg.required_participants), self.cfg.participant_timeout)
        elif self.master is None and self.cfg.start_after:
            self._wait_alive(set(self.cfg.start_after), self.cfg.participant_timeout)

    def _wait_alive(self, nodes: set[str], timeout: float) -> None:
        """Realtime: block until every node in ``nodes`` holds its liveliness token; TimeoutError naming the
        missing ones after ``timeout`` wall s (or at once if stopped)."""
        log.info("realtime: starting the clock once %s are up (at most %.0f s)", ", ".join(sorted(nodes)), timeout)
        deadline = time.monotonic() + timeout
        while True:
            missing = nodes - self.node.alive_nodes(timeout=0.5)
            if not missing:
                return
            if self._stop.is_set():
                raise TimeoutError("stopped while waiting for the stack to come up")
            if time.monotonic() >= deadline:
                raise TimeoutError(f"nodes did not come up within {timeout:.0f} s: {', '.join(sorted(missing))}")
            self._stop.wait(0.1)

    def tick(self, seq: int, t: float, period: float, stage: msgs.TickStage = "all",
             stamps: list[float] | None = None) -> float | None:
        if self.master is not None:
            self.finish_tick()
            return self.master.tick(seq, t, period, stage, stamps)
        return None

    def begin_tick(self, seq: int, t: float, period: float, stage: msgs.TickStage,
                   stamps: list[float]) -> None:
        if self.master is not None:
            self.finish_tick()
            self._pending_tick = self.master.begin(seq, t, period, stage, stamps)

    def _command_arrived(self, t: float) -> bool:
        with self._cmd_lock:
            return any(c.stamp >= t - 1e-9 for c in self._commands)

    def await_command(self, t: float) -> bool:
        if self._pending_tick is None:
            return False
        assert self.master is not None
        done, _ = self.master.wait(self._pending_tick, lambda: self._command_arrived(t))
        if done:
            self._pending_tick = None
        return not done

    def finish_tick(self) -> None:
        if self._pending_tick is not None:
            assert self.master is not None
            self.master.wait(self._pending_tick)
            self._pending_tick = None

    def abandon_tick(self) -> None:
        self._pending_tick = None

    def take_commands(self, upto: float | None = None) -> list[msgs.JointCommand]:
        # ``upto``: a frame exchange brings the commands of several periods at once (lockstep); realtime
        # resampling takes those stamped up to the period's instant
        with self._cmd_lock:
            if upto is None:
                cmds, self._commands = self._commands, []
                return cmds
            n = 0
            while n < len(self._commands) and self._commands[n].stamp <= upto + 1e-9:
                n += 1
            cmds, self._commands = self._commands[:n], self._commands[n:]
            return cmds
