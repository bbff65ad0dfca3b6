"""``ballplate run``: one scenario on the full stack (router, robot, servo, high level), to the end, with records."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ballplate.cli import UserError
from ballplate.scenarios import BALLS, CLOCKS, CONTROLLERS, DRIVERS, PLANNERS, SCENARIOS, FaultSpec, RunConfig, \
    ScenarioError, parse_point, parse_rotation


def add_stack_arguments(p: argparse.ArgumentParser, *, clock: bool = True, duration: bool = True) -> None:
    """The options shared by ``run`` and ``up`` (``up`` is always realtime and has no duration)."""
    p.add_argument("--scenario", choices=list(SCENARIOS), default="paper-test-1",
                   help="which experiment (default paper-test-1)")
    p.add_argument("--controller", choices=list(CONTROLLERS), default="ipbc", help="default ipbc")
    p.add_argument("--planner", choices=list(PLANNERS), default=None,
                   help="path planner for re-orientation (default: paper for the paper's tests, shortest for "
                        "custom); a paper plan that leaves the workspace is refused")
    p.add_argument("--start", metavar="X,Y", help="initial ball position in the plate frame, m")
    p.add_argument("--goal", metavar="X,Y", help="goal ball position in the plate frame, m")
    p.add_argument("--goal-rotation", metavar="R", help="goal orientation, body to plate: nine numbers, row-major")
    p.add_argument("--driver", default="pybullet", metavar="DRIVER",
                   help=f"the robot: {', '.join(DRIVERS)} (simulated; default pybullet) or module:Class, a "
                        f"RobotDriver subclass of your own (importable; checked before anything starts)")
    p.add_argument("--robot-address", metavar="HOST", default=None,
                   help="--driver franka: the FR3 to drive, HOST[:1337] (its FCI address), or franka-sim (start "
                        "franka-sim on this machine for the run); plate, ball and cameras are simulated on the "
                        "arm's measured flange (mixed HIL, realtime)")
    if clock:
        p.add_argument("--clock", choices=list(CLOCKS), default=None,
                       help="default lockstep (realtime with --driver franka: the arm keeps its own clock)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of every random source (default 0)")
    if duration:
        p.add_argument("--duration", type=float, metavar="S", help="cap on simulated time, s")
    p.add_argument("--out", metavar="DIR", help="run directory (default runs/<timestamp>-<scenario>)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="fault to inject, KIND[@T][:key=value,...] (repeatable)")
    p.add_argument("--realism", default="ideal", metavar="PROFILE",
                   help="imperfections of the simulated world: ideal (default), paper or harsh "
                        "(`ballplate realism` lists them)")
    p.add_argument("--calibration", metavar="FILE",
                   help="the stereo calibration the vision uses (from `ballplate calibrate`) instead of the "
                        "robot's published nominal one")
    # realtime runs (and `up`) keep the plain ball by default: reading the markers costs ~15 ms a stereo pair
    # here, most of a 20 ms frame, which a realtime high level does not have
    p.add_argument("--ball", choices=list(BALLS), default=None,
                   help="marked: coded dots, the orientation is also seen and fused with odometry; plain: the "
                        "paper's ball, orientation integrated from rolling only (default: marked in lockstep, "
                        "plain in realtime)")
    p.add_argument("--perturb", action="append", default=[], metavar="KEY=VALUE",
                   help="set one imperfection, overriding the profile, e.g. camera.rig_offset_mm=2 (repeatable)")


MIN_FREE_MB = 100.0
"""Free space a run needs on the disk of its run directory (records, recording, figures, report), in MB; the
environment's BALLPLATE_MIN_FREE_MB overrides it (a run that fills the disk anyway ends ``failed: disk full``)."""


def check_out_dir(out: str | None) -> None:
    """A run directory must be new or empty: the services would resume from (or overwrite) an old run's files.
    Its disk must have MIN_FREE_MB free."""
    if out and Path(out).exists() and (not Path(out).is_dir() or any(Path(out).iterdir())):
        raise UserError(f"--out {out} already exists and is not an empty directory")
    import os

    from ballplate_runtime.diskio import free_bytes

    try:
        need = float(os.environ.get("BALLPLATE_MIN_FREE_MB", MIN_FREE_MB))
    except ValueError:
        raise UserError(f"BALLPLATE_MIN_FREE_MB={os.environ['BALLPLATE_MIN_FREE_MB']!r} is not a number") from None
    free = free_bytes(out or "runs") / 1e6
    if free < need:
        raise UserError(f"{out or 'runs/'}: {free:.1f} MB free on its disk, a run needs at least {need:g} MB "
                        f"(BALLPLATE_MIN_FREE_MB)")


def load_calibration(path: str | None) -> dict | None:
    """``--calibration FILE`` as the StereoCalibration message (a dict) the high level takes; a file that is not
    a calibration of this station's cameras is a UserError (exit 2)."""
    if path is None:
        return None
    import msgspec

    from ballplate_common.calibration import CalibrationError, from_json
    from ballplate_common.station import DEFAULT_STATION

    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise UserError(f"--calibration {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        calib = from_json(text, expect=DEFAULT_STATION.stereo_rig().build())
    except CalibrationError as exc:
        raise UserError(f"--calibration {path}: {exc}") from None
    return msgspec.to_builtins(calib.to_msg())


def default_ball(ball: str | None, clock: str) -> str:
    """``--ball`` when given, else marked in lockstep and plain in realtime (see add_stack_arguments)."""
    return ball if ball is not None else ("plain" if clock == "realtime" else "marked")


def config_from_args(args: argparse.Namespace, *, clock: str | None = None) -> RunConfig:
    """The RunConfig the options describe; a bad value is a UserError (one line, exit 2)."""
    check_out_dir(args.out)
    clock = clock or getattr(args, "clock", None) or ("realtime" if args.driver == "franka" else "lockstep")
    calibration = load_calibration(getattr(args, "calibration", None))
    try:
        from ballplate.lab.faults import check_faults

        specs = [FaultSpec.parse(f) for f in args.fault]
        check_faults(specs, clock)
        return RunConfig.build(
            args.scenario, controller=args.controller, planner=args.planner,
            start=parse_point(args.start, "--start") if args.start is not None else None,
            goal=parse_point(args.goal, "--goal") if args.goal is not None else None,
            goal_rotation=parse_rotation(args.goal_rotation) if args.goal_rotation is not None else None,
            driver=args.driver, clock=clock, seed=args.seed, robot_address=args.robot_address or "",
            duration=getattr(args, "duration", None), out_dir=args.out or "",
            faults=specs, realism=args.realism, perturb=args.perturb,
            tolerance_mm=getattr(args, "tolerance_mm", None), tolerance_rad=getattr(args, "tolerance_rad", None),
            calibration=calibration, ball=default_ball(getattr(args, "ball", None), clock))
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def register(sub) -> None:
    p = sub.add_parser("run", help="run a scenario on the full stack and write its report",
                       description="Start the Zenoh router, the robot, the servo and the high level, run the "
                                   "scenario to its end, then write report.json, figures and recording.rrd.")
    add_stack_arguments(p)
    p.add_argument("--tolerance-mm", type=float, default=None, metavar="MM",
                   help="largest true final position error of a successful run (default 5); exit 1 beyond it")
    p.add_argument("--tolerance-rad", type=float, default=None, metavar="RAD",
                   help="largest true final orientation error d_r of a successful re-orientation (default 0.05)")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS (per-service certificates) + access control at the router (<out>/secure/)")
    p.add_argument("--config", metavar="FILE.toml",
                   help="read the run's options from a TOML file (keys: the long option names, '-' as '_'); "
                        "options on the command line override it")
    p.add_argument("--print-config", action="store_true",
                   help="print the effective options as a TOML run file and exit")
    p.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                   help="realtime: run the robot's and the servo's loops and the bus under SCHED_FIFO at N (the "
                        "high level at N-10; --driver franka: the 1 kHz loop at N+15 and franka-sim at N+20); "
                        "needs root or CAP_SYS_NICE, else each process says so and runs normally (default 0: off)")
    p.add_argument("--calibrate", action="store_true",
                   help="first calibrate the (simulated) stereo head as `ballplate calibrate` does, with this "
                        "run's realism, seed and driver, and let the vision use that calibration "
                        "(<out>/calibration.json); pybullet or kinematic driver")
    p.set_defaults(func=run, run_parser=p)


def calibrate_first(args: argparse.Namespace, cfg: RunConfig):
    """``run --calibrate``: the calibration a lab does before its experiment, of the head this run's world
    draws (same realism, perturbations, seed and driver as ``ballplate calibrate`` with those options).
    (RunConfig using it, the calibration run), or None if the calibration failed (then the run directory holds
    a report.json, status failed, and stderr one line). :func:`check_calibrate` has refused what cannot apply."""
    import dataclasses

    import msgspec

    from ballplate_common.calibration import CalibrationError

    from ballplate import calibrate

    try:
        res = calibrate.run(cfg.realism, seed=cfg.seed, driver=cfg.driver)
    except CalibrationError as exc:
        # a run that could not calibrate is a failed run, with its report (a campaign counts it as such)
        from ballplate import report
        from ballplate.launcher import default_run_dir

        run_dir = Path(cfg.out_dir) if cfg.out_dir else default_run_dir(cfg.scenario)
        run_dir.mkdir(parents=True, exist_ok=True)
        report.write_report(run_dir, cfg.with_(out_dir=str(run_dir)).as_dict(), status="failed",
                            end_reason=f"calibration failed: {exc}")
        print(f"ballplate run: --calibrate: the calibration failed: {exc} (report: {run_dir / 'report.json'})",
              file=sys.stderr)
        return None
    e = res.truth_errors
    print(f"calibration: {res.result.views} views, reprojection RMS {res.result.rms:.3f} px; against the true head: "
          f"camera position {e['position_mm']:.3f} mm, rotation {e['rotation_deg']:.4f} deg, focal "
          f"{e['focal_pct']:.3f} %", file=sys.stderr)
    return dataclasses.replace(cfg, calibration=msgspec.to_builtins(res.result.calibration.to_msg())), res


def check_calibrate(args: argparse.Namespace) -> None:
    """``--calibrate``'s own mistakes, before anything else is checked or loaded."""
    if getattr(args, "calibration", None):
        raise UserError("--calibrate and --calibration exclude each other (calibrate here, or use a file)")
    if args.driver not in ("pybullet", "kinematic"):
        raise UserError(f"--calibrate needs a simulated driver, pybullet or kinematic (got {args.driver!r}): "
                        f"calibrate a real head from its own images")


def write_calibration(run_dir: Path, cal) -> None:
    """<run>/calibration.json: the file ``run --calibration`` takes (the run can be repeated with it), and
    calibration_errors.json: its error against the simulated true head, and the nominal calibration's."""
    import json

    from ballplate_common.calibration import to_json

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "calibration.json").write_text(to_json(cal.result))
    (run_dir / "calibration_errors.json").write_text(json.dumps(
        {"views": cal.result.views, "reprojection_rms_px": cal.result.rms, "error_vs_truth": cal.truth_errors,
         "nominal_error_vs_truth": cal.nominal_errors, "skipped": cal.skipped}, indent=2) + "\n")


def priorities(cfg: RunConfig, priority: int) -> dict:
    """``--realtime-priority``'s Launcher arguments (per-process overrides, the router's and franka-sim's)."""
    from ballplate.commands.bench import realtime_overrides

    if not 0 <= priority <= 79:
        raise UserError(f"--realtime-priority {priority}: must be 0 (off) to 79 (the FR3's loop runs 20 above it)")
    if not priority:
        return {}
    if cfg.clock != "realtime":
        raise UserError("--realtime-priority is for realtime runs (--clock realtime)")
    overrides = realtime_overrides(priority) or {}
    bus = overrides.pop("launcher", {}).get("bus_priority", 0)
    out: dict = {"overrides": overrides, "bus_priority": bus}
    if cfg.driver == "franka":   # the arm's own loop above everything; franka-sim stands in for its controller
        overrides["robot"]["driver_config"] = {**cfg.driver_config(), "loop_priority": priority + 15}
        out["franka_sim_priority"] = priority + 20
    return out


def run(args: argparse.Namespace) -> int:
    from ballplate.launcher import Launcher, summary_lines

    if getattr(args, "calibrate", False):
        check_calibrate(args)
    cfg = config_from_args(args)
    launcher_priorities = priorities(cfg, args.realtime_priority)   # its mistakes exit 2 before anything runs
    if args.print_config:
        from ballplate.run_file import effective, to_toml

        args.clock = cfg.clock          # the effective clock (its default depends on the driver)

        sys.stdout.write(to_toml(effective(args, args.run_parser)))
        return 0
    cal = None
    if getattr(args, "calibrate", False):
        done = calibrate_first(args, cfg)
        if done is None:
            return 1
        cfg, cal = done
    res = Launcher(cfg, secure=getattr(args, "secure", False), **launcher_priorities).run()
    if cal is not None:
        write_calibration(res.run_dir, cal)
    out = sys.stdout if res.exit_code == 0 else sys.stderr
    for line in summary_lines(res):
        print(line, file=out)
    if res.error:
        print(res.error, file=sys.stderr)
    return res.exit_code
