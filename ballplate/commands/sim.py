"""``ballplate sim --hold-tilt ROLL,PITCH --duration S --out DIR [--ball-start X,Y] [--driver pybullet|kinematic]
[--seed N]``: the simulated robot alone, no router, no services: the plate held at a constant tilt by the
robot process's own IK, the ball rolling from rest; writes ``DIR/ground_truth.csv`` and prints a summary
(the ball's fitted acceleration against the rolling model's (5/7) g sin(tilt))."""
from __future__ import annotations

import math
import os


def _pair(text: str, what: str) -> tuple[float, float]:
    from ballplate.cli import UserError

    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise UserError(f"{what} must be two numbers separated by a comma (got {text!r})") from None
    if len(vals) != 2 or not all(math.isfinite(v) for v in vals):
        raise UserError(f"{what} must be two finite numbers separated by a comma (got {text!r})")
    return vals  # type: ignore[return-value]


def register(sub) -> None:
    p = sub.add_parser("sim", help="run the simulated robot alone with the plate held at a constant tilt")
    p.add_argument("--hold-tilt", required=True, metavar="ROLL,PITCH", help="plate tilt, rad (world roll, pitch)")
    p.add_argument("--duration", required=True, type=float, metavar="S", help="simulated seconds")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (ground_truth.csv)")
    p.add_argument("--ball-start", default="0,0", metavar="X,Y", help="ball start on the plate, m (default 0,0)")
    p.add_argument("--driver", default="pybullet", choices=("pybullet", "kinematic"))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args) -> int:
    from ballplate.cli import UserError
    from hil_sim.driver import ConfigError
    from hil_sim.ground_truth import read_ground_truth
    from hil_sim.process.config import RobotProcessConfig
    from hil_sim.robot_process import run_local

    roll, pitch = _pair(args.hold_tilt, "--hold-tilt")
    bx, by = _pair(args.ball_start, "--ball-start")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0 (got {args.seed})")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UserError(f"--out {args.out} exists and is not a directory")
    if not (math.isfinite(args.duration) and 0 < args.duration <= 3600):
        raise UserError(f"--duration must be in (0, 3600] s (got {args.duration})")
    if max(abs(roll), abs(pitch)) > math.radians(10):
        raise UserError(f"--hold-tilt beyond 10 deg ({roll}, {pitch})")
    from ballplate_common.params import DEFAULT_PARAMS

    if max(abs(bx), abs(by)) > DEFAULT_PARAMS.workspace_half:
        raise UserError(f"--ball-start must be within +-{DEFAULT_PARAMS.workspace_half} m ({bx}, {by})")
    try:
        cfg = RobotProcessConfig.from_dict({
            "driver": args.driver, "duration": args.duration, "seed": args.seed, "out_dir": args.out,
            "ball_start": [bx, by], "hold_tilt": [roll, pitch], "publish_images": False})
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    from ballplate_runtime.bus import stop_on_signals

    status, stats = run_local(cfg, stop_on_signals())
    if status != 0:
        return status
    gt = read_ground_truth(f"{args.out}/ground_truth.csv")
    g = DEFAULT_PARAMS.g
    # expected acceleration in the plate frame: (5/7) times gravity's in-plane component
    from ballplate_common.plate import gravity_in_plate

    expected = (5.0 / 7.0) * gravity_in_plate(roll, pitch, 1.0, g)[:2]
    measured = [gt.acceleration(0), gt.acceleration(1)] if len(gt) >= 3 else [math.nan, math.nan]
    print(f"wrote {args.out}/ground_truth.csv: {len(gt)} rows, t = 0 .. {gt.t[-1]:.3f} s "
          f"({stats.wall_time:.2f} s wall, realtime factor {stats.realtime_factor:.1f})")
    print(f"ball acceleration (plate frame): measured ({measured[0]:+.5f}, {measured[1]:+.5f}) m/s^2, "
          f"model (5/7) g sin(tilt) ({expected[0]:+.5f}, {expected[1]:+.5f}) m/s^2")
    return 0
