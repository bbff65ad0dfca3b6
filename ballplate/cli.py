"""The ``ballplate`` command. Each subcommand lives in ``ballplate/commands/<name>.py`` and exposes
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``.

User errors (bad arguments, values out of range) exit 2 with one line on stderr, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys

from ballplate_runtime.logs import LOG_LEVELS   # (no Zenoh behind it: the CLI starts fast)

# each is ballplate/commands/<name>.py with register(sub); tests/test_cli_errors.py has misuse cases for every one
COMMANDS = ("plan", "analyze", "sim", "run", "up", "demo", "service", "keys", "bench", "realism", "schema", "calibrate",
            "deploy", "status", "campaign", "view", "replay", "secure")


class UserError(Exception):
    """A mistake of the user's: reported as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse prints usage + message; we print one line
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


_NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def join_negative_values(argv: list[str]) -> list[str]:
    """``--start -0.07,0.002`` -> ``--start=-0.07,0.002``: argparse would take the value for an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok.startswith("--") and "=" not in tok and i + 1 < len(argv) and _NEGATIVE_VALUE.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


EXTRAS = {"pybullet": "sim", "pybullet_data": "sim", "rerun": "viz", "matplotlib": "viz", "mcap": "viz",
          "ray": "campaign"}
"""Top-level module -> the extra of pyproject.toml that installs it."""



def package_version() -> str:
    """The installed distribution's version (its metadata), else the source tree's ``ballplate.__version__``."""
    from importlib import metadata

    try:
        return metadata.version("ballplate")
    except metadata.PackageNotFoundError:     # run from a source tree that was never installed
        from ballplate import __version__

        return __version__


def _add_log_level(p: argparse.ArgumentParser, top: bool) -> None:
    # The top-level option sets the level; the same option after any (sub)command overrides it
    # (SUPPRESS: a subcommand not given it does not reset the top-level value).
    p.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, metavar="LEVEL",
                   default=None if top else argparse.SUPPRESS,
                   help="DEBUG, INFO, WARNING, ERROR or CRITICAL, for this command and every process it starts "
                        "(default: $BALLPLATE_LOG, else INFO)")
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):   # aliases map to the same parser
                _add_log_level(child, top=False)


def apply_log_level(level: str | None) -> str:
    """--log-level, else $BALLPLATE_LOG, else INFO; exported as $BALLPLATE_LOG, which every service (in this
    process or started by the launcher) reads in ``ballplate_runtime.logs.setup_logging``."""
    import logging
    import os

    value = (level or os.environ.get("BALLPLATE_LOG") or "").strip().upper()
    if not value:
        return "INFO"           # nothing asked: every process's default
    if value not in LOG_LEVELS:
        raise UserError(f"BALLPLATE_LOG={value} is not a log level (choose from {', '.join(LOG_LEVELS)})")
    os.environ["BALLPLATE_LOG"] = value
    logging.getLogger("ballplate").setLevel(value)
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="ballplate", description="Rolling-sphere reconfiguration on a robot-held plate.")
    parser.add_argument("--version", action="version", version=f"ballplate {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"ballplate.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"ballplate.commands.{name}":
                continue  # not written yet
            raise
        mod.register(sub)
    _add_log_level(parser, top=True)
    parser.commands = sub.choices   # name -> its parser (run files are read against run's own options)
    return parser


def _command_index(argv: list[str]) -> int | None:
    """Index of the command name in ``argv`` (past the top-level options, e.g. ``--log-level X``)."""
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--log-level":
            i += 2
            continue
        if not tok.startswith("-"):
            return i
        i += 1
    return None


def main(argv: list[str] | None = None) -> int:
    argv = join_negative_values(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    i = _command_index(argv)
    if i is not None and argv[i] == "run" and any(t == "--config" or t.startswith("--config=") for t in argv[i + 1:]):
        from ballplate.run_file import RunFileError, expand

        try:   # the file's options first: the command line's own override them
            argv = [*argv[:i + 1], *join_negative_values(expand(argv[i + 1:], parser.commands["run"]))]
        except RunFileError as exc:
            sys.stderr.write(f"ballplate run: error: {exc}\n")
            return 2
    args = parser.parse_args(argv)
    try:
        apply_log_level(args.log_level)
        return int(args.func(args) or 0)
    except UserError as exc:
        sys.stderr.write(f"ballplate {args.command}: error: {exc}\n")
        return 2
    except ModuleNotFoundError as exc:   # a core install (no extras) asked for the simulation or the records
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        sys.stderr.write(f"ballplate {args.command}: error: needs {exc.name.split('.')[0]}, which the core install "
                         f"does not have: pip install 'ballplate[{extra}]'\n")
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:   # `ballplate keys --json | head`: the reader left; no traceback, and none at exit
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    # `python -m ballplate.cli`: run the importable module's main, so that `except UserError` catches the
    # UserError the commands import from `ballplate.cli` (under -m this file is `__main__`, a second copy).
    from ballplate.cli import main as _main

    raise SystemExit(_main())
