"""What the simulated drivers share (:class:`SimulatedDriver`): the physics clock, the stereo head, ground truth
and the true world's imperfections every simulated robot has. The contract itself is :mod:`hil_sim.driver`."""
from __future__ import annotations

import abc
import dataclasses
import math
import os
import typing
from typing import Any

import numpy as np

from ballplate_common import messages as msgs
from ballplate_common.camera import StereoCalibration
from ballplate_common.config import ConfigError
from ballplate_common.kinematics import JointLimits, rotation_exp
from hil_sim.driver import (CONFIGURED_STATES, DriverConfig, FloatArray, GroundTruthSample, JointStateSample,
                            RobotDriver, StereoFrame)

if typing.TYPE_CHECKING:
    from ballplate_common.station import StationConfig


class SimulatedDriver(RobotDriver):
    """What the simulated drivers share: a fixed physics step counted in integers (no float drift in the
    clock), stereo frames every ``frame_period`` of simulated time (the scene is snapshotted at the capture
    instant and rendered lazily in :meth:`capture`, so unread frames cost nothing), the stereo head of the
    station, the initial posture (the plate at ``initial_tilt`` about the nominal centre), and ground truth.

    Subclasses provide the physics: ``_load``/``_unload``, ``_substep(q_target, v_target)`` and
    ``_scene() -> (world_from_plate, ball_centre_world, ball_rotation_world)`` (the rotation of whatever
    body frame the physics uses; the ball's own body frame is fixed by ``ball_orientation`` at t=0).

    The true world's imperfections that every simulated robot shares are applied here (docs/REALISM.md):
    ``robot.joint_lag_ms`` (the joints track a first-order lag of their targets), ``robot.encoder_noise_rad``
    (noise on the positions :meth:`read` publishes, not on the physics), ``ball.radius_error_mm``
    (:attr:`params` is the true ball, :attr:`nominal_params` the one the services believe) and
    ``ball.spin_drift_rad_s`` (the ball's orientation drifts about the plate normal). The contact keys
    (``ball.rolling_friction``, ``ball.spinning_friction``) are each driver's physics.
    """

    simulated = True

    def __init__(self, config: DriverConfig, station: "StationConfig | None" = None, physics_dt: float = 0.001):
        from ballplate_common.station import DEFAULT_STATION

        super().__init__(config)
        self.station = station or DEFAULT_STATION
        self.nominal_params = self.station.params
        err = config.imperfection("ball.radius_error_mm")
        # the true ball: radius off the nominal, same mass (a solid sphere: its inertia follows the radius)
        self.params = dataclasses.replace(self.nominal_params, rho=self.nominal_params.rho + 1e-3 * err) \
            if err else self.nominal_params
        self.physics_dt = float(physics_dt)
        self._frame_every = self._ratio(config.frame_period, "frame_period")
        self._ratio(config.control_period, "control_period")
        self._n = 0
        self.arm = self.station.arm_model()
        self._calib = self.station.stereo_rig().build()      # nominal: what calibration() publishes
        from ballplate_common.realism import true_stereo_calibration

        # the head as it truly is (camera.* realism keys): what the renderer draws, never published
        self.true_calibration = true_stereo_calibration(self._calib, config.realism, config.seed)
        self._renderer: Any = None
        self._pending: tuple[float, FloatArray, FloatArray, FloatArray] | None = None
        self._body_from_start = np.eye(3)     # ball body frame := plate frame at t=0
        self._applied = np.array(self.station.home_q, float)   # joint target applied in the last substep
        self.initial_q = self._initial_posture()
        self._lag_tau = 1e-3 * config.imperfection("robot.joint_lag_ms")
        # exact discretisation of y' = (u - y)/tau over one physics step with u held
        self._lag_alpha = -math.expm1(-self.physics_dt / self._lag_tau) if self._lag_tau > 0 else 1.0
        self._lagged = self._applied.copy()   # the lagged joint target (the lag's state)
        self._encoder_sigma = config.imperfection("robot.encoder_noise_rad")
        # counter-based: the noise of physics step n is the same however often or seldom read() is called
        self._encoder_key = np.random.SeedSequence([int(config.seed), *b"robot.encoder_noise_rad"]) \
            .generate_state(2, np.uint64)
        self._spin_drift = config.imperfection("ball.spin_drift_rad_s")
        self._drift = np.eye(3)               # spin drift, accumulated on the physics body frame
        self._description: msgs.ArmDescriptionMsg | None = None

    def _ratio(self, period: float, name: str) -> int:
        k = round(period / self.physics_dt)
        if k < 1 or abs(k * self.physics_dt - period) > 1e-9:
            raise ConfigError(f"{name} ({period}) must be a multiple of the physics step ({self.physics_dt})")
        return k

    def _initial_posture(self) -> FloatArray:
        home = np.array(self.station.home_q, float)
        res = self.arm.solve_plate_orientation(tuple(self.config.initial_tilt), home,
                                               np.array(self.station.plate_center), q_comfort=home,
                                               max_iterations=200, position_tolerance=1e-9,
                                               rotation_tolerance=1e-9)
        if res.position_error > 1e-6 or res.rotation_error > 1e-6:
            raise ConfigError(f"initial_tilt {self.config.initial_tilt} is not reachable with the plate centre "
                              f"at {self.station.plate_center}")
        return res.q

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.arm.joint_names)

    @property
    def limits(self) -> JointLimits:
        return self.arm.limits

    def _arm_description(self) -> msgs.ArmDescriptionMsg | None:
        """The station's arm, nominal (the true world's imperfections are not the arm's description)."""
        if self._description is None:
            from ballplate_common.arm import station_description

            self._description = station_description(self.station, f"{type(self).__name__}: "
                                                    f"{os.path.basename(self.station.urdf)}, {self.station.ee_link}")
        return self._description

    @property
    def image_noise_sigma(self) -> float:
        """Sensor noise, gray levels: the realism key ``image.noise_sigma`` when the run sets it (``ballplate run``
        always does; its ideal default is the config's 2.0), else ``DriverConfig.image_noise_sigma``."""
        if "image.noise_sigma" in self.config.realism:
            return self.config.imperfection("image.noise_sigma")
        return self.config.image_noise_sigma

    # -------------------------------------------------------------- lifecycle
    def _on_configure(self) -> None:
        self._n = 0
        self._pending = None
        if self.config.images:
            from hil_sim.renderer import Appearance, StereoRenderer

            imp = self.config.imperfection
            look = Appearance(marker_pattern=self.config.ball_pattern) if self.config.ball_pattern != "axes" else None
            self._renderer = StereoRenderer(self.true_calibration, self.params, noise_sigma=self.image_noise_sigma,
                                            seed=self.config.seed, blur_px=imp("image.blur_px"),
                                            contrast=imp("image.contrast"), appearance=look)
        self._load()
        self._applied = self._measured_position()
        self._lagged = self._applied.copy()
        self._drift = np.eye(3)
        T_wp, _, R_wb = self._scene()
        R0 = np.array(self.config.ball_orientation, float).reshape(3, 3)
        self._body_from_start = R_wb.T @ T_wp[:3, :3] @ R0    # so that R_pb(0) = ball_orientation
        self._snapshot()

    def _on_activate(self) -> None:
        self._applied = self._measured_position()
        self._lagged = self._applied.copy()

    def _on_shutdown(self) -> None:
        self._unload()

    def _on_cleanup(self) -> None:
        self._unload()

    def _on_error(self, reason: str) -> bool:
        try:
            self._unload()
        except Exception:
            pass
        return True

    @abc.abstractmethod
    def _load(self) -> None: ...

    @abc.abstractmethod
    def _unload(self) -> None: ...

    @abc.abstractmethod
    def _substep(self, q_target: FloatArray, v_target: FloatArray) -> None: ...

    @abc.abstractmethod
    def _scene(self) -> tuple[FloatArray, FloatArray, FloatArray]: ...

    # -------------------------------------------------------------- clock and stepping
    def _now(self) -> float:
        return self._n * self.physics_dt

    @property
    def physics_steps(self) -> int:
        return self._n

    def period_times(self, n: int, dt: float) -> list[float]:
        k = self._ratio(dt, "period")
        return [(self._n + i * k) * self.physics_dt for i in range(n)]   # as _now() will compute them

    def next_capture_time(self) -> float | None:
        if not self.config.images:
            return math.inf
        fe = self._frame_every        # a pair is snapshotted whenever the step count reaches a multiple
        return (self._n // fe + 1) * fe * self.physics_dt

    def _step(self, dt: float) -> None:
        n = round(dt / self.physics_dt)
        if n < 1 or abs(n * self.physics_dt - dt) > 1e-9:
            raise ValueError(f"step({dt}) is not a multiple of the physics step {self.physics_dt}")
        h = self.physics_dt
        max_step = self.limits.velocity * h
        for _ in range(n):
            self.check_watchdog()
            q, v = self.target_at(self._now())
            if self._lag_tau > 0:   # robot.joint_lag_ms: the joints follow a first-order lag of the target
                self._lagged = self._lagged + self._lag_alpha * (q - self._lagged)
                q, v = self._lagged, (q - self._lagged) / self._lag_tau
            # the joints' own velocity limit, substep by substep: a target that jumps is ramped to at vmax
            q_a = np.minimum(np.maximum(q, self._applied - max_step), self._applied + max_step)   # np.clip, cheaper
            v_a = np.where(q_a != q, (q_a - self._applied) / h, v)
            self._applied = q_a
            self._substep(q_a, v_a)
            if self._spin_drift:
                self._drift_step(h)
            self._n += 1
            if self._n % self._frame_every == 0:
                self._snapshot()

    def _drift_step(self, h: float) -> None:
        """ball.spin_drift_rad_s: the true ball turns about the plate normal at this rate on top of the
        physics. A sphere's dynamics do not depend on its orientation, so the turn is accumulated on the
        physics body frame (``R_true = R_physics @ D``, ``D' = drift [R_physics^T n]x D``) instead of being
        forced into the solver, where it would fight the spinning friction."""
        T_wp, _, R_wb = self._scene()
        u = R_wb.T @ T_wp[:3, 2]
        self._drift = rotation_exp(self._spin_drift * h * u) @ self._drift

    def _ball_rotation(self, R_wb: FloatArray) -> FloatArray:
        """The true ball's body frame in the world, from the physics body frame."""
        return R_wb @ self._drift @ self._body_from_start

    def _snapshot(self) -> None:
        if self.config.images:
            T_wp, c, R_wb = self._scene()
            self._pending = (self._now(), T_wp.copy(), c.copy(), self._ball_rotation(R_wb))

    # -------------------------------------------------------------- state interfaces
    def _capture(self) -> StereoFrame | None:
        if self._pending is None:
            return None
        stamp, T_wp, c, R_wb = self._pending
        self._pending = None
        left, right = self._renderer.render(T_wp, c, R_wb)
        return StereoFrame(stamp, left, right)

    def _calibration(self) -> StereoCalibration:
        return self._calib

    def read(self) -> JointStateSample:
        """Measured joints; with ``robot.encoder_noise_rad`` the positions carry Gaussian noise (seeded, drawn
        per physics step), the physics and the velocities do not."""
        sample = super().read()
        if self._encoder_sigma > 0:
            gen = np.random.Generator(np.random.Philox(key=self._encoder_key, counter=[0, self._n, 0, 0]))
            sample = dataclasses.replace(sample, position=sample.position
                                         + gen.normal(0.0, self._encoder_sigma, sample.position.shape))
        return sample

    def ground_truth(self) -> GroundTruthSample:
        from ballplate_common.plate import roll_pitch
        from ballplate_common.rotations import quaternion_wxyz

        self._require("ground_truth()", CONFIGURED_STATES)
        T_wp, c, R_wb = self._scene()
        R_wp = T_wp[:3, :3]
        pos = R_wp.T @ (c - T_wp[:3, 3])
        R_pb = R_wp.T @ self._ball_rotation(R_wb)
        quat = np.array(quaternion_wxyz(R_pb))   # closed form, w >= 0 (scipy's values, ~100x cheaper)
        roll, pitch = roll_pitch(R_wp)
        return GroundTruthSample(self._now(), pos, quat, roll, pitch, T_wp, c)
