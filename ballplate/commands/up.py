"""``ballplate up``: the full stack in realtime, until Ctrl-C / SIGTERM (then the records are completed)."""
from __future__ import annotations

import argparse
import sys

from ballplate.commands.run import add_stack_arguments, config_from_args


def register(sub) -> None:
    p = sub.add_parser("up", help="run the stack in realtime until stopped",
                       description="The same stack as `ballplate run`, paced to the wall clock, running until "
                                   "Ctrl-C or SIGTERM; then the records are completed and the report written.")
    add_stack_arguments(p, clock=False, duration=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ballplate.launcher import Launcher, summary_lines

    cfg = config_from_args(args, clock="realtime")
    print(f"ballplate up: {cfg.scenario} in realtime; Ctrl-C stops the stack", file=sys.stderr)
    res = Launcher(cfg, forever=True).run()
    for line in summary_lines(res):
        print(line, file=sys.stdout if res.exit_code == 0 else sys.stderr)
    if res.error:
        print(res.error, file=sys.stderr)
    return res.exit_code
