"""What the high level refuses of its inputs, and why: each check returns the rejection's reason (and detail)
or None; :meth:`~.core.HighLevel.reject` counts and logs it. Malformed inputs are counted, never raised."""
from __future__ import annotations

import math

import numpy as np

from ballplate_common import messages as msgs
from ballplate_common.camera import StereoCalibration, is_rigid_pose
from ballplate_common.kinematics import ArmModel

Refusal = tuple[str, str]   # (reason, detail): counted per reason


def calibration_refusal(calib: StereoCalibration, current: StereoCalibration | None) -> str | None:
    """An implausible calibration, or one other than ``current`` (the vision's locks and geometry were built on
    the first)."""
    if not (is_rigid_pose(calib.world_from_left) and is_rigid_pose(calib.world_from_right)):
        return "calibration with a non-rigid camera pose"
    if calib.baseline < 1e-3:
        return "calibration with a zero baseline"
    if current is not None:
        same = (calib.left == current.left and calib.right == current.right
                and np.allclose(calib.world_from_left, current.world_from_left)
                and np.allclose(calib.world_from_right, current.world_from_right))
        if not same:
            return "calibration change refused"
    return None


def joint_state_refusal(js: msgs.JointState, arm: ArmModel) -> Refusal | None:
    if list(js.name) != arm.joint_names:
        return "joint state for other joints", str(list(js.name)[:8])
    q = np.asarray(js.position, float)
    if np.any(q < arm.limits.lower - 0.1) or np.any(q > arm.limits.upper + 0.1):
        return "joint state out of range", ""
    return None


def images_refusal(img: msgs.StereoImagePair, calibration: StereoCalibration | None,
                   last_stamp: float | None) -> Refusal | None:
    """Images of another size than the calibration's, or not newer than the last pair used (``last_stamp``)."""
    if calibration is not None and (img.width, img.height) != (calibration.left.width, calibration.left.height):
        return "images of another size than the calibration", f"{img.width}x{img.height}"
    if last_stamp is not None and img.stamp <= last_stamp:
        return "stale images", f"stamp {img.stamp:.4f} <= {last_stamp:.4f}"
    return None


def servo_status_refusal(st: msgs.ServoStatus) -> Refusal | None:
    vals = (st.plate_roll, st.plate_pitch, st.setpoint_age)
    if not all(math.isfinite(v) for v in vals) or abs(st.plate_roll) > 0.6 or abs(st.plate_pitch) > 0.6 \
            or st.rejected < 0 or st.clamped < 0 or st.setpoint_age < -1.0:
        return "servo status out of range", repr(vals)
    return None
