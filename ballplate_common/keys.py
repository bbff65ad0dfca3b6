"""Every key expression of the bus, with its schema, publisher and rate: defined once, here.

``ballplate keys --json`` prints this table; access-control rules in ``deploy/`` are generated from it.
Keys live under a namespace (default ``ballplate``) so that several stacks can share a router.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from . import messages as m

_FIELD = re.compile(r"\{(\w+)\}")


@dataclass(frozen=True)
class KeySpec:
    name: str                    # short identifier used in code and configs
    pattern: str                 # key expression below the namespace; "{node}" is filled per publisher
    schema: type[m.Message] | None  # None: a liveliness token, no payload
    publisher: str               # node that publishes (robot, servo, high-level, any)
    rate: str                    # nominal rate, human readable
    description: str
    max_payload: int = 8192      # bytes: larger payloads are dropped by the router and rejected at decode

    def key(self, namespace: str = "ballplate", **fields: str) -> str:
        return f"{namespace}/" + self.pattern.format(**fields)

    def wildcard(self, namespace: str = "ballplate") -> str:
        return f"{namespace}/" + _FIELD.sub("*", self.pattern)

    def owned(self, namespace: str, node: str) -> str:
        """The keys ``node`` owns: ``{node}`` filled, any other field (an incarnation) a wildcard."""
        return f"{namespace}/" + _FIELD.sub(lambda mo: node if mo.group(1) == "node" else "*", self.pattern)


# ---- the driver contract: a robot process (simulated or hardware) serves these ----
JOINT_STATE = KeySpec("joint_state", "robot/joint_state", m.JointState, "robot", "200 Hz",
                      "measured joint positions, velocities, efforts")
JOINT_COMMAND = KeySpec("joint_command", "robot/joint_command", m.JointCommand, "servo", "200 Hz",
                        "joint position targets with velocity feed-forward (clamped to limits by the driver)")
STEREO_IMAGES = KeySpec("stereo_images", "robot/camera/stereo", m.StereoImagePair, "robot", "50 Hz",
                        "synchronized mono8 stereo pair, stamped at capture",
                        max_payload=2 * 640 * 480 + 4096)   # the 640x480 pair plus its header
STEREO_CALIBRATION = KeySpec("stereo_calibration", "robot/camera/calibration", m.StereoCalibrationMsg, "robot",
                             "once on activation (also a queryable)", "stereo intrinsics and extrinsics",
                             max_payload=16384)
ARM_DESCRIPTION = KeySpec("arm_description", "robot/arm/description", m.ArmDescriptionMsg, "robot",
                          "once on configure (also a queryable)",
                          "the arm's kinematics (URDF), base, plate mounting, home posture and limits",
                          max_payload=16384)
ROBOT_LIFECYCLE = KeySpec("robot_lifecycle", "robot/lifecycle", m.LifecycleState, "robot", "on change",
                          "driver lifecycle state")
GROUND_TRUTH = KeySpec("ground_truth", "sim/ground_truth", m.GroundTruth, "robot", "200 Hz (simulation only)",
                       "true ball pose, for records; hardware drivers do not publish it")

# ---- lockstep clock (the robot process is the master) ----
CLOCK_TICK = KeySpec("clock_tick", "clock/tick", m.ClockTick, "robot", "every control period (lockstep)",
                     "simulated time reached; participants answer with clock_ack")
CLOCK_ACK = KeySpec("clock_ack", "clock/ack/{node}", m.ClockAck, "participant", "per tick (lockstep)",
                    "participant finished its work for a tick")
CLOCK_PARTICIPANT = KeySpec("clock_participant", "clock/participant/{node}/{incarnation}", None, "participant",
                            "liveliness", "lockstep participant registration (liveliness token), one per process "
                            "incarnation")

# ---- services ----
PLATE_SETPOINT = KeySpec("plate_setpoint", "servo/plate_setpoint", m.PlateSetpoint, "high-level", "50 Hz",
                         "desired plate roll/pitch in the world frame")
SERVO_STATUS = KeySpec("servo_status", "servo/status", m.ServoStatus, "servo", "200 Hz",
                       "servo mode, watchdog, counters")
BALL_ESTIMATE = KeySpec("ball_estimate", "highlevel/ball_estimate", m.BallEstimate, "high-level", "50 Hz",
                        "filtered ball state and odometry orientation")
HIGHLEVEL_STATUS = KeySpec("highlevel_status", "highlevel/status", m.HighLevelStatus, "high-level", "50 Hz",
                           "phase, plan progress, errors, counters")
NODE_ALIVE = KeySpec("node_alive", "alive/{node}", None, "any", "liveliness", "a node is up (liveliness token)")
NODE_LIFECYCLE = KeySpec("node_lifecycle", "lifecycle/{node}", m.LifecycleState, "any", "on change",
                         "every node's lifecycle state")
NODE_STATUS = KeySpec("node_status", "status/{node}", m.NodeStatus, "any", "queryable (latched)",
                      "a node's current lifecycle state and counters, answered on query (ballplate status)")

ALL_KEYS: tuple[KeySpec, ...] = (
    JOINT_STATE, JOINT_COMMAND, STEREO_IMAGES, STEREO_CALIBRATION, ARM_DESCRIPTION, ROBOT_LIFECYCLE, GROUND_TRUTH,
    CLOCK_TICK, CLOCK_ACK, CLOCK_PARTICIPANT,
    PLATE_SETPOINT, SERVO_STATUS, BALL_ESTIMATE, HIGHLEVEL_STATUS, NODE_ALIVE, NODE_LIFECYCLE, NODE_STATUS,
)


def max_payload() -> int:
    """The largest payload any key allows (the router's limit for keys outside the table)."""
    return max(k.max_payload for k in ALL_KEYS)


def key_table(namespace: str = "ballplate") -> list[dict]:
    """The table printed by ``ballplate keys --json``."""
    return [
        {
            "name": k.name,
            "key": k.wildcard(namespace),
            "schema": k.schema.schema_name() if k.schema else "liveliness",
            "publisher": k.publisher,
            "rate": k.rate,
            "max_payload": k.max_payload,
            "description": k.description,
        }
        for k in ALL_KEYS
    ]
