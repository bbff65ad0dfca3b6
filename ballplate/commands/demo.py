"""``ballplate demo``: the paper's Test 1 on the full simulated stack, headless, then what came out of it."""
from __future__ import annotations

import argparse
import sys

from ballplate.cli import UserError
from ballplate.scenarios import DRIVERS, SCENARIOS, RunConfig, ScenarioError


def register(sub) -> None:
    p = sub.add_parser("demo", help="the paper's Test 1, end to end, with a short summary",
                       description="Runs the paper's Test 1 (roll the ball to a goal position and orientation) on "
                                   "the simulated robot, over Zenoh, and prints where the results are.")
    p.add_argument("--driver", choices=list(DRIVERS), default="pybullet", help="simulated robot (default pybullet)")
    p.add_argument("--out", metavar="DIR", help="run directory (default runs/<timestamp>-paper-test-1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ballplate.launcher import Launcher, summary_lines

    from ballplate.commands.run import check_out_dir

    check_out_dir(args.out)
    try:
        cfg = RunConfig.build("paper-test-1", driver=args.driver, out_dir=args.out or "")
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    sc = SCENARIOS["paper-test-1"]
    launcher = Launcher(cfg)
    say = sys.stdout.write
    say("ballplate demo - " + sc.title + "\n")
    say(f"  the ball rolls from ({cfg.start[0]:.3f}, {cfg.start[1]:.3f}) m to ({cfg.goal[0]:.3f}, {cfg.goal[1]:.3f}) m"
        " and must end up turned to R_d = [e1 e3 -e2];\n"
        f"  a simulated 7-dof arm ({cfg.driver}) tilts the plate, a stereo camera sees the ball, and the servo and\n"
        "  high-level controller talk to it over Zenoh, each in its own process.\n"
        f"  run directory: {launcher.run_dir}\n\n")
    sys.stdout.flush()
    res = launcher.run()
    say("\n")
    lines = summary_lines(res)
    say(("Finished: " if res.exit_code == 0 else "The demo did not complete: ") + lines[0] + "\n")
    for line in lines[1:-1]:
        say(line + "\n")
    if res.error:
        say(res.error + "\n")
    d = res.run_dir
    if res.exit_code != 0:
        say(f"  logs:      {d / 'logs'}/\n")
    if res.figures:
        say("  figures:   " + ", ".join(str(f) for f in res.figures) + "\n")
    if (d / "recording.rrd").exists():
        say(f"  recording: {d / 'recording.rrd'}   (view: rerun {d / 'recording.rrd'})\n")
    say(f"  report:    {d / 'report.json'}\n")
    return res.exit_code
