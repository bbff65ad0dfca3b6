"""``ballplate schema``: JSON Schema of the run files (``run --config``) and of every process's config."""
from __future__ import annotations

import argparse
import json


def register(sub) -> None:
    p = sub.add_parser("schema", help="print the JSON Schema of run files and service configs",
                       description="JSON Schema of a run file (ballplate run --config FILE.toml) and of the config "
                                   "file each process takes (ballplate service NAME --config FILE.json).")
    p.add_argument("which", nargs="?", choices=["run", "robot", "servo", "high-level"],
                   help="one schema only (default: all, as one JSON object keyed by name)")
    p.set_defaults(func=run)


def schemas(run_parser: argparse.ArgumentParser) -> dict[str, dict]:
    import msgspec

    from ballplate.run_file import json_schema
    from hil_sim.process.config import RobotProcessConfig
    from services.highlevel.config import HighLevelConfig
    from services.servo.config import ServoConfig

    return {"run": json_schema(run_parser, "ballplate run file"),
            "robot": msgspec.json.schema(RobotProcessConfig),
            "servo": msgspec.json.schema(ServoConfig),
            "high-level": msgspec.json.schema(HighLevelConfig)}


def run(args: argparse.Namespace) -> int:
    from ballplate.cli import build_parser

    out = schemas(build_parser().commands["run"])
    print(json.dumps(out[args.which] if args.which else out, indent=2))
    return 0
