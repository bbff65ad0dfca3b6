"""Conformance of every RobotDriver to the driver contract (hil_sim/driver.py, docs/DRIVERS.md).

Parametrized over :data:`DRIVER_FACTORIES`. A new driver (a hardware one included) runs the same suite
against itself by naming a factory ``module:function`` in ``BALLPLATE_CONFORMANCE_DRIVERS`` (comma
separated); the factory takes DriverConfig keyword overrides and returns an unconfigured driver. Time is
advanced with :func:`advance`: ``step()`` for simulated drivers, a wait on the driver's own clock otherwise.
"""
from __future__ import annotations

import importlib
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from ballplate_common import messages as msgs
from hil_sim.driver import CommandError, DriverError, LifecycleError, RobotDriver


def _pybullet(**kw: Any) -> RobotDriver:
    from hil_sim.pybullet_robot.driver import PybulletDriverConfig, PybulletRobotDriver

    return PybulletRobotDriver(PybulletDriverConfig(**kw))


def _kinematic(**kw: Any) -> RobotDriver:
    from hil_sim.kinematic_robot.driver import KinematicDriverConfig, KinematicRobotDriver

    return KinematicRobotDriver(KinematicDriverConfig(**kw))


DRIVER_FACTORIES: dict[str, Callable[..., RobotDriver]] = {"pybullet": _pybullet, "kinematic": _kinematic}
for _spec in filter(None, os.environ.get("BALLPLATE_CONFORMANCE_DRIVERS", "").split(",")):
    _mod, _, _fn = _spec.strip().partition(":")
    DRIVER_FACTORIES[_spec.strip()] = getattr(importlib.import_module(_mod), _fn)

PERIOD = 0.005


@pytest.fixture(params=sorted(DRIVER_FACTORIES))
def make(request) -> Callable[..., RobotDriver]:
    made: list[RobotDriver] = []

    def factory(**kw: Any) -> RobotDriver:
        d = DRIVER_FACTORIES[request.param](**kw)
        made.append(d)
        return d

    yield factory
    for d in made:
        if d.state in ("unconfigured", "inactive", "active"):
            d.shutdown()


def advance(d: RobotDriver, dt: float) -> None:
    """Let ``dt`` of driver time pass, in control periods."""
    if d.simulated:
        for _ in range(round(dt / PERIOD)):
            d.step(PERIOD)
    else:
        end = d.now() + dt
        while d.now() < end:
            time.sleep(0.001)


def active(make: Callable[..., RobotDriver], **kw: Any) -> RobotDriver:
    d = make(**kw)
    d.configure()
    d.activate()
    return d


# ----------------------------------------------------------------------------------------- lifecycle
def test_legal_lifecycle_path_notifies_every_change(make) -> None:
    d = make(images=False)
    seen: list[str] = []
    d.listeners.append(lambda state, detail: seen.append(state))
    assert d.state == "unconfigured"
    d.configure()
    d.activate()
    d.deactivate()
    d.cleanup()
    d.configure()
    d.activate()
    d.shutdown()
    assert seen == ["inactive", "active", "inactive", "unconfigured", "inactive", "active", "finalized"]
    assert d.state == "finalized"


@pytest.mark.parametrize("state,illegal", [
    ("unconfigured", ("activate", "deactivate", "cleanup")),
    ("inactive", ("configure", "deactivate")),
    ("active", ("configure", "activate", "cleanup")),
    ("finalized", ("configure", "activate", "deactivate", "cleanup", "shutdown")),
])
def test_illegal_transitions_are_refused(make, state: str, illegal: tuple[str, ...]) -> None:
    d = make(images=False)
    path = {"unconfigured": [], "inactive": ["configure"], "active": ["configure", "activate"],
            "finalized": ["shutdown"]}[state]
    for t in path:
        getattr(d, t)()
    for t in illegal:
        with pytest.raises(LifecycleError):
            getattr(d, t)()
        assert d.state == state
    with pytest.raises(LifecycleError):
        d.on_error()                       # only legal in 'error'


def test_interfaces_need_the_right_state(make) -> None:
    d = make(images=False)
    with pytest.raises(LifecycleError):
        d.read()                           # not configured
    d.configure()
    assert len(d.read().position) == d.dof  # state interfaces work once configured
    with pytest.raises(LifecycleError):
        d.write(d.read().position)         # commands only when active
    d.activate()
    d.write(d.read().position)
    d.deactivate()
    with pytest.raises(LifecycleError):
        d.write(d.read().position)


def test_failure_enters_error_and_on_error_recovers(make) -> None:
    d = make(images=False)
    if not d.simulated:
        pytest.skip("error injection uses step() of a simulated driver")
    d.configure()
    d.activate()
    with pytest.raises(DriverError):
        d.step(0.0005)                     # not a multiple of the physics step: the driver fails
    assert d.state == "error"
    with pytest.raises(LifecycleError):
        d.activate()
    assert d.on_error() is True
    assert d.state == "unconfigured"
    d.configure()                          # configurable again, from scratch
    assert d.now() == 0.0


# ----------------------------------------------------------------------------------------- rates
def test_frames_every_20_ms_of_driver_time_and_joint_state_each_read(make) -> None:
    pytest.importorskip("hil_sim.renderer")
    d = active(make)
    calib = d.calibration()
    stamps = []
    for k in range(41):                    # 0 .. 0.2 s
        js = d.read()
        assert js.stamp == pytest.approx(d.now(), abs=1e-12)
        assert len(js.position) == len(js.velocity) == len(js.effort) == d.dof
        frame = d.capture()
        if frame is not None:
            assert frame.stamp == pytest.approx(d.now(), abs=1e-9)   # captured at this instant
            assert frame.left.shape == frame.right.shape == (calib.left.height, calib.left.width)
            assert frame.left.dtype == np.uint8 and frame.left.std() > 1.0
            stamps.append(frame.stamp)
        assert d.capture() is None         # a frame is delivered once
        if k < 40:
            advance(d, PERIOD)
    assert stamps == pytest.approx([0.02 * i for i in range(11)], abs=1e-9)


def test_ball_is_where_the_ground_truth_says_in_the_images(make) -> None:
    pytest.importorskip("hil_sim.renderer")
    d = active(make, ball_start=(0.06, -0.04))
    frame = d.capture()
    gt = d.ground_truth()
    if gt is None:
        pytest.skip("hardware has no ground truth")
    calib = d.calibration()
    for side, img in (("left", frame.left), ("right", frame.right)):
        u, v = calib.project(side, gt.ball_world[None])[0]
        assert img[int(round(v)), int(round(u))] > np.percentile(img, 90)   # the ball is the bright disc


# ----------------------------------------------------------------------------------------- schemas
def test_messages_built_from_the_driver_validate(make) -> None:
    pytest.importorskip("hil_sim.renderer")
    d = active(make)
    built: list[msgs.Message] = [d.read().to_msg(3), d.capture().to_msg(1), d.calibration().to_msg(d.now()),
                                 d.lifecycle_msg(d.now())]
    gt = d.ground_truth()
    if gt is not None:
        built.append(gt.to_msg(3))
        assert np.allclose(gt.quaternion, [1, 0, 0, 0]) and gt.position[2] == pytest.approx(0.035, abs=1e-4)
    for m in built:
        back = msgs.decode(type(m), msgs.encode(m))    # decode() validates
        assert back == m


def test_the_arm_description_is_the_arm_the_driver_drives(make) -> None:
    """What the services build their kinematics from: a valid message, the driver's joints and limits, and a
    chain whose plate at the measured posture is where the description says the plate centre is held."""
    from ballplate_common.arm import ArmSetup

    d = make(images=False)
    d.configure()
    desc = d.arm_description()
    assert desc is not None, "every driver of the project describes its arm"
    setup = ArmSetup.from_description(msgs.decode(msgs.ArmDescriptionMsg, msgs.encode(desc)))
    assert tuple(setup.arm.joint_names) == tuple(d.joint_names)
    assert np.array_equal(setup.arm.limits.upper, d.limits.upper) and \
        np.array_equal(setup.arm.limits.velocity, d.limits.velocity)
    q = d.read().position
    assert np.linalg.norm(setup.arm.world_from_plate(q)[:3, 3] - setup.plate_center) < 1e-3


# ----------------------------------------------------------------------------------------- limits
def test_position_beyond_the_limit_is_clamped_never_executed(make) -> None:
    d = active(make, images=False)
    lim = d.limits
    q0 = d.read().position
    target = q0.copy()
    target[6] = lim.upper[6] + 0.5         # beyond joint 7's limit (and within the schema's 2 pi)
    for _ in range(200):                   # 1 s of commands at the target
        res = d.write(target)
        assert res.clamped and res.position[6] <= lim.upper[6]
        advance(d, PERIOD)
    q = d.read().position
    assert q[6] <= lim.upper[6] + 1e-3
    assert q[6] > q0[6] + 0.5              # it did move towards the (clamped) target
    assert d.clamp_count >= 200


def test_velocity_beyond_the_limit_is_clamped_and_jumps_are_rate_limited(make) -> None:
    d = active(make, images=False)
    vmax = d.limits.velocity
    q0 = d.read().position
    v = np.zeros(d.dof)
    v[0] = 2.0 * vmax[0]                   # feed-forward beyond the limit
    t_w = d.now()
    res = d.write(q0, v)
    assert res.clamped and res.velocity[0] == pytest.approx(vmax[0])
    target = q0.copy()
    target[0] += 1.0                       # a 1 rad jump in one command
    res = d.write(target)
    # a hardware clock runs on between the two writes: the first one's feed-forward has moved the target since
    assert res.clamped and abs(res.position[0] - q0[0]) <= vmax[0] * (PERIOD + d.now() - t_w) + 1e-12
    peak, t0 = 0.0, d.now()
    for _ in range(40):                    # 0.2 s of the same far target
        d.write(target)
        advance(d, PERIOD)
        js = d.read()
        peak = max(peak, abs(js.velocity[0]))
        assert abs(js.position[0] - q0[0]) <= vmax[0] * (d.now() - t0 + PERIOD) + 2e-3
        assert d.limits.lower[0] <= js.position[0] <= d.limits.upper[0]
    assert peak <= 1.05 * vmax[0]
    for _ in range(200):                   # and it settles there (an arm at its effort limit may overshoot:
        d.write(target)                    # 300 N m cannot stop joint 1 from 10 rad/s within the ramp)
        advance(d, PERIOD)
    assert abs(d.read().position[0] - target[0]) < 0.01


@pytest.mark.parametrize("bad", ["short", "nan", "text"])
def test_malformed_commands_are_refused(make, bad: str) -> None:
    d = active(make, images=False)
    q0 = d.read().position
    cmd: Any = {"short": q0[:3], "nan": np.r_[q0[:-1], math.nan], "text": ["a"] * d.dof}[bad]
    with pytest.raises(CommandError):
        d.write(cmd)
    assert d.state == "active" and d.refused_count == 1
    advance(d, 0.05)
    assert np.allclose(d.read().position, q0, atol=2e-3)   # nothing of it was executed


# ----------------------------------------------------------------------------------------- hold
def test_holds_when_commands_stop(make) -> None:
    d = active(make, images=False, command_timeout=0.02)
    q0 = d.read().position
    v = np.zeros(d.dof)
    v[6] = 0.5
    for k in range(20):                    # 0.1 s moving joint 7 at 0.5 rad/s
        d.write(q0 + v * (k * PERIOD), v)
        advance(d, PERIOD)
    assert not d.holding
    last_target = q0 + v * (19 * PERIOD)
    advance(d, 0.05)                       # commands stopped: beyond command_timeout
    assert d.holding and d.hold_count == 1
    advance(d, 0.1)
    q1 = d.read()
    advance(d, 0.2)
    q2 = d.read()
    assert np.allclose(q1.position, q2.position, atol=1e-4)      # holds still
    assert np.max(np.abs(q2.velocity)) < 1e-2
    assert abs(q2.position[6] - last_target[6]) <= 0.5 * PERIOD + 2e-3   # where the last command was going
