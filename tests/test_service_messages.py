"""Both services as real subprocesses survive malformed input on every key they subscribe to (random bytes, a
wrong schema version, NaN/inf, values out of range for the schema or for the service), count every one of
them in their status, and keep working: lockstep ticks are still answered, commands and statuses still flow."""
from __future__ import annotations

import math
import queue

import msgspec
import numpy as np

from ballplate_common import keys
from ballplate_common import messages as m
from ballplate_common.camera import StereoRigConfig
from ballplate_common.plate import roll_pitch
from tests.test_servo import DT, LockstepRig, joint_state, start_service, stop_service

RNG = np.random.default_rng(42)


def random_payloads(n: int = 5) -> list[bytes]:
    return [bytes(RNG.integers(0, 256, int(RNG.integers(0, 64)), dtype=np.uint8)) for _ in range(n)] + [b""]


def raw_of(msg: m.Message) -> dict:
    return msgspec.msgpack.decode(m.encode(msg))


def encode_raw(raw: dict) -> bytes:
    return msgspec.msgpack.encode(raw)


def wrong_version(msg: m.Message) -> bytes:
    raw = raw_of(msg)
    name, version = raw["schema"].split("/")
    raw["schema"] = f"{name}/{int(version) + 1}"
    return encode_raw(raw)


def with_fields(msg: m.Message, **fields) -> bytes:
    raw = raw_of(msg)
    raw.update(fields)
    return encode_raw(raw)


def non_finite(msg: m.Message, field: str) -> list[bytes]:
    raw = raw_of(msg)
    out = []
    for bad in (math.nan, math.inf, -math.inf):
        v = raw[field]
        raw[field] = [bad] + v[1:] if isinstance(v, list) else bad
        out.append(encode_raw(raw))
        raw[field] = v
    return out


def test_servo_survives_malformed_input_on_every_key(zenoh_router, tmp_path):
    from services.servo.config import ServoConfig

    arm = ServoConfig().station.arm_model()
    proc = start_service("servo", {"clock": "lockstep"}, tmp_path)
    rig = LockstepRig(arm)
    try:
        rig.master.wait_for(["servo"], timeout=60)
        raw = {spec.name: rig.raw(spec) for spec in (keys.PLATE_SETPOINT, keys.JOINT_STATE, keys.CLOCK_TICK)}
        k = 0

        def ticks(n: int, sp=(0.05, -0.03)) -> None:
            nonlocal k
            for _ in range(n):
                k += 1
                t = k * DT
                rig.tick(t, m.PlateSetpoint(stamp=t, seq=k, roll=sp[0], pitch=sp[1]) if k % 4 == 0 else None)

        ticks(40)
        assert rig.commands and rig.statuses[-1].mode == "tracking" and rig.statuses[-1].rejected == 0
        t = k * DT
        sp = m.PlateSetpoint(stamp=t, roll=0.0, pitch=0.0)
        js = joint_state(arm, rig.q, t)
        tick = m.ClockTick(stamp=t, seq=k, period=DT)
        bad: dict[str, list[bytes]] = {
            "plate_setpoint": [
                *random_payloads(), wrong_version(sp), *non_finite(sp, "roll"), *non_finite(sp, "pitch_rate"),
                with_fields(sp, roll=1.0),                                     # schema: > 30 deg
                with_fields(sp, roll="high"),                                  # schema: wrong type
                m.encode(m.JointCommand(stamp=t, position=[0.0], velocity=[0.0])),   # another schema
                with_fields(sp, roll=math.radians(25)),                        # servo: > reject_tilt
                with_fields(sp, pitch_rate=8.0),                               # servo: > reject_rate
                with_fields(sp, stamp=t + 100.0),                              # servo: from the future
                with_fields(sp, stamp=max(t - 0.5, 0.0)),                      # servo: stale
            ],
            "joint_state": [
                *random_payloads(), wrong_version(js), *non_finite(js, "position"),
                with_fields(js, position=js.position[:6]),                    # schema: sizes differ
                with_fields(js, name=js.name[:6], position=js.position[:6], velocity=js.velocity[:6],
                            effort=js.effort[:6]),                            # servo: other joints
                with_fields(js, position=[3.5] + js.position[1:]),           # servo: beyond the joint limit
                with_fields(js, stamp=max(t - 0.5, 0.0)),                    # servo: stale
            ],
            "clock_tick": [
                *random_payloads(), wrong_version(tick), *non_finite(tick, "stamp"),
                with_fields(tick, period=5.0),                                # schema: period out of range
                with_fields(tick, seq=10**9, stamp=t + 50.0),                 # guard: forged jump (never acked)
                with_fields(tick, seq=k - 5, stamp=t - 5 * DT),               # guard: going back
            ],
        }
        expected = sum(len(v) for v in bad.values())
        for name, payloads in bad.items():
            for p in payloads:
                raw[name].put(p)
            ticks(4)
        ticks(80, sp=(-0.04, 0.06))      # and it keeps working: tracks a new setpoint
        last = rig.statuses[-1]
        print(f"\nservo rejected {last.rejected} malformed messages ({expected} sent)")
        assert last.rejected == expected
        assert last.mode == "tracking" and not last.watchdog_tripped
        assert np.allclose(roll_pitch(arm.world_from_plate(rig.q)[:3, :3]), (-0.04, 0.06), atol=2e-4)
        assert rig.master.dropped == [] and proc.poll() is None
        assert rig.commands[-1].stamp == k * DT                 # answered the very last tick
    finally:
        rig.close()
        log = stop_service(proc, tmp_path, "servo")
    assert proc.returncode == 0, log
    assert "Traceback" not in log


class HighLevelRig(LockstepRig):
    """Adds what the high level needs from a robot: stereo pairs every 4th tick and a calibration queryable."""

    def __init__(self, arm, calib):
        super().__init__(arm, name="hl-rig")
        self.calib = calib
        self.img_pub = self.node.publisher(keys.STEREO_IMAGES)
        self.node.serve(keys.STEREO_CALIBRATION, lambda: calib.to_msg())
        self.node.subscribe(keys.HIGHLEVEL_STATUS)
        self.node.subscribe(keys.BALL_ESTIMATE)
        self.hl_status: list[m.HighLevelStatus] = []
        self.setpoints: list[m.PlateSetpoint] = []
        self.node.subscribe(keys.PLATE_SETPOINT)
        w, h = calib.left.width, calib.left.height
        self.blank = bytes(w * h)

    def tick(self, t: float, setpoint=None) -> None:
        if round(t / DT) % 4 == 0:
            w, h = self.calib.left.width, self.calib.left.height
            self.img_pub.put(m.StereoImagePair(stamp=t, width=w, height=h, left=self.blank, right=self.blank))
        super().tick(t, setpoint)

    def drain(self) -> None:
        while True:
            try:
                ev = self.node.events.get_nowait()
            except queue.Empty:
                return
            if isinstance(ev.msg, m.HighLevelStatus):
                self.hl_status.append(ev.msg)
            elif isinstance(ev.msg, m.PlateSetpoint):
                self.setpoints.append(ev.msg)


def test_high_level_survives_malformed_input_on_every_key(zenoh_router, tmp_path):
    from ballplate_common.station import StationConfig

    arm = StationConfig().arm_model()
    calib = StereoRigConfig(width=64, height=48).build()
    proc = start_service("high-level", {"clock": "lockstep", "run_dir": str(tmp_path / "run"),
                                        "goal": [0.08, -0.08], "goal_rotation": [1, 0, 0, 0, 0, -1, 0, 1, 0]},
                         tmp_path)
    rig = HighLevelRig(arm, calib)
    try:
        rig.master.wait_for(["high-level"], timeout=60)
        specs = (keys.STEREO_IMAGES, keys.JOINT_STATE, keys.SERVO_STATUS, keys.STEREO_CALIBRATION, keys.CLOCK_TICK)
        raw = {spec.name: rig.raw(spec) for spec in specs}
        k = 0

        def ticks(n: int) -> None:
            nonlocal k
            for _ in range(n):
                k += 1
                rig.tick(k * DT)

        # until the calibration has been fetched (a query: wall-clock timing), then a little more
        for _ in range(200):
            ticks(20)
            if rig.hl_status and "calibration" not in rig.hl_status[-1].detail:
                break
        ticks(20)
        st = rig.hl_status[-1]
        assert st.phase == "acquiring" and st.rejected == 0 and st.detail == "looking for the ball"
        t = k * DT
        w, h = calib.left.width, calib.left.height
        img = m.StereoImagePair(stamp=t, width=w, height=h, left=rig.blank, right=rig.blank)
        js = joint_state(arm, rig.q, t)
        ss = m.ServoStatus(stamp=t, mode="tracking", watchdog_tripped=False, plate_roll=0.0, plate_pitch=0.0,
                           setpoint_age=0.01, rejected=0, clamped=0)
        cal = calib.to_msg(stamp=t)
        tick = m.ClockTick(stamp=t, seq=k, period=DT)
        other = StereoRigConfig(width=64, height=48, baseline=0.2).build().to_msg(stamp=t)
        skewed = list(cal.world_from_left)
        skewed[0] = 1.5
        bad: dict[str, list[bytes]] = {
            "stereo_images": [
                *random_payloads(), wrong_version(img),
                with_fields(img, left=b"\x00" * 10),                           # schema: buffer size
                with_fields(img, width=5),                                     # schema: size out of range
                with_fields(img, stamp=math.nan),                              # schema: not finite
                m.encode(m.StereoImagePair(stamp=t + 1e-3, width=32, height=32, left=bytes(1024),
                                           right=bytes(1024))),                # service: not the calibrated size
                with_fields(img, stamp=max(t - 0.5, 0.0)),                    # service: stale
            ],
            "joint_state": [
                *random_payloads(), wrong_version(js), *non_finite(js, "velocity"),
                with_fields(js, name=["a"] * 7),                              # service: other joints
                with_fields(js, position=[4.0] * 7),                          # service: beyond the limits
            ],
            "servo_status": [
                *random_payloads(), wrong_version(ss),
                with_fields(ss, mode="dancing"),                              # schema: not a mode
                with_fields(ss, plate_roll=math.nan),                         # service: NaN (no schema check)
                with_fields(ss, plate_pitch=math.inf),
                with_fields(ss, plate_roll=2.0),                              # service: out of range
                with_fields(ss, rejected=-3),
            ],
            "stereo_calibration": [
                *random_payloads(), wrong_version(cal), *non_finite(cal, "world_from_right"),
                with_fields(cal, world_from_left=skewed),                     # service: not a rigid pose
                m.encode(other),                                              # service: a changed calibration
            ],
            "clock_tick": [
                *random_payloads(), wrong_version(tick), *non_finite(tick, "period"),
                with_fields(tick, seq=10**9, stamp=t + 50.0),                 # guard: forged jump
            ],
        }
        expected = sum(len(v) for v in bad.values())
        for name, payloads in bad.items():
            for p in payloads:
                raw[name].put(p)
            ticks(8)
        n_before = len(rig.hl_status)
        ticks(60)
        fresh = rig.hl_status[n_before:]
        last = fresh[-1]
        print(f"\nhigh level rejected {last.rejected} malformed messages ({expected} sent)")
        assert last.rejected == expected
        # still working: a status per 50 Hz frame, level setpoints while acquiring, every tick answered
        assert len(fresh) == 15 and last.stamp == k * DT and last.phase == "acquiring"
        assert rig.setpoints[-1].stamp == k * DT and rig.setpoints[-1].roll == 0.0
        assert rig.master.dropped == [] and proc.poll() is None
    finally:
        rig.close()
        log = stop_service(proc, tmp_path, "high-level")
    assert proc.returncode == 0, log
    assert "Traceback" not in log
    assert (tmp_path / "run" / "estimates.csv").exists() and (tmp_path / "run" / "checkpoint.json").exists()


def test_service_command_rejects_bad_names_and_configs_in_one_line(tmp_path):
    """``ballplate service NAME --config FILE``: user errors exit 2 with one line, no traceback."""
    import subprocess
    import sys

    from ballplate.commands.service import SERVICES

    assert {"robot", "servo", "high-level", "router"} <= set(SERVICES)
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    unknown_key = tmp_path / "unknown.json"
    unknown_key.write_text('{"watchdog": 0.1}')
    bad_value = tmp_path / "value.json"
    bad_value.write_text('{"controller": "pid", "gains": {"kp": 1, "kd": 1, "ki": 9}}')
    cases = [
        (["bogus", "--config", str(bad_json)], "unknown service 'bogus'"),
        (["servo", "--config", str(tmp_path / "missing.json")], "not found"),
        (["servo", "--config", str(bad_json)], "bad.json"),
        (["servo", "--config", str(unknown_key)], "unknown key(s) watchdog"),
        (["high-level", "--config", str(bad_value)], "Hurwitz"),
    ]
    for argv, expect in cases:
        p = subprocess.run([sys.executable, "-m", "ballplate.cli", "service", *argv], capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 2, (argv, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and expect in lines[0] and "Traceback" not in p.stderr, (argv, p.stderr)
