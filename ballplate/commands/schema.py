"""``ballplate schema``: JSON Schema of the run files (``run --config``) and of every process's config."""
from __future__ import annotations

import argparse
import json


def register(sub) -> None:
    p = sub.add_parser("schema", help="print the JSON Schema of run files and service configs",
                       description="JSON Schema of a run file (ballplate run --config FILE.toml) and of the config "
                                   "file each process takes (ballplate service NAME --config FILE.json).")
    from ballplate.processes import PROCESS_MODULES

    p.add_argument("which", nargs="?", choices=["run", *PROCESS_MODULES],
                   help="one schema only (default: all, as one JSON object keyed by name)")
    p.set_defaults(func=run)


def schemas(run_parser: argparse.ArgumentParser) -> dict[str, dict]:
    """The run file's schema and every process's config schema (each process module's ``Config``)."""
    import msgspec

    from ballplate.processes import PROCESS_MODULES, process_module
    from ballplate.run_file import json_schema

    return {"run": json_schema(run_parser, "ballplate run file"),
            **{name: msgspec.json.schema(process_module(name).Config) for name in PROCESS_MODULES}}


def run(args: argparse.Namespace) -> int:
    from ballplate.cli import build_parser

    out = schemas(build_parser().commands["run"])
    print(json.dumps(out[args.which] if args.which else out, indent=2))
    return 0
