"""``ballplate service NAME --config FILE``: run one process of the stack in the foreground.

Every process module has the same entry shape: ``Config`` (its config dataclass, built by the core's one loader
through ``Config.from_dict``) and ``run(config) -> exit status``. Modules are imported only when their service
is started (the servo must not pay for the robot's pybullet import, and vice versa).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ballplate.processes import PROCESS_MODULES as SERVICES, process_module


def register(sub) -> None:
    p = sub.add_parser("service", help="run one process of the stack (robot, servo, high-level, router, recorder)")
    p.add_argument("name", metavar="NAME", help=f"one of: {', '.join(SERVICES)}")
    p.add_argument("--config", required=True, metavar="FILE", help="the service's JSON config")
    p.set_defaults(func=run)


def run(args) -> int:
    from ballplate_runtime.signals import defer_signals

    defer_signals()   # first: a SIGTERM while the service imports must not be lost (PID 1 in a container)
    from ballplate.cli import UserError

    if args.name not in SERVICES:
        raise UserError(f"unknown service {args.name!r} (choose from {', '.join(SERVICES)})")
    path = Path(args.config)
    if not path.is_file():
        raise UserError(f"config file {args.config} not found")
    try:   # every service's config is one JSON object: say so before a service trips over anything else
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object, got {type(data).__name__}")
    try:
        module = process_module(args.name)
        config_class, entry = module.Config, module.run
    except (ModuleNotFoundError, AttributeError) as exc:
        raise UserError(f"service {args.name!r} is not available ({exc})") from None
    from ballplate_common.config import ConfigError   # every service's (ScenarioError is one too)

    try:
        # a bad config (unknown key, value out of range, or one the service finds unusable on start): one line
        return int(entry(config_class.from_dict(data)) or 0)
    except ConfigError as exc:
        raise UserError(f"{path}: {exc}") from None
    except ConnectionError as exc:   # no router at the configured endpoint after the bounded wait: one line
        print(f"ballplate service {args.name}: {exc}", file=sys.stderr)
        return 1
