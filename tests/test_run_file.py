"""Declarative runs (``run --config FILE.toml``, ``--print-config``) and ``ballplate schema``: in process, through
``ballplate.cli.main`` (nothing is launched: every case stops at ``--print-config`` or at an error)."""
from __future__ import annotations

import json
import tomllib

import pytest

from ballplate import cli
from ballplate.run_file import file_argv, json_schema, to_toml


def main(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = cli.main(argv)
    except SystemExit as exc:   # argparse's own errors (OneLineParser: one line, exit 2)
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


RUN_FILE = """\
scenario = "custom"
start = [0.05, -0.1]
goal = [-0.1, 0.1]
goal_rotation = [0, -1, 0, 1, 0, 0, 0, 0, 1]
driver = "kinematic"
seed = 3
fault = ["vision-blackout@4+0.5"]

[perturb]
"camera.rig_offset_mm" = 2
"""


@pytest.fixture
def run_file(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text(RUN_FILE)
    return p


def effective(argv: list[str], capsys) -> dict:
    code, out, err = main(["run", *argv, "--print-config"], capsys)
    assert code == 0, err
    return tomllib.loads(out)


def test_a_run_file_sets_every_option_it_names(run_file, capsys):
    cfg = effective(["--config", str(run_file)], capsys)
    assert cfg["scenario"] == "custom" and cfg["driver"] == "kinematic" and cfg["seed"] == 3
    assert cfg["start"] == [0.05, -0.1] and cfg["goal"] == [-0.1, 0.1]
    assert cfg["goal_rotation"] == [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert cfg["fault"] == ["vision-blackout@4+0.5"] and cfg["perturb"] == {"camera.rig_offset_mm": 2}
    assert cfg["controller"] == "ipbc" and cfg["clock"] == "lockstep"    # defaults are shown too


def test_the_command_line_overrides_the_file(run_file, capsys):
    cfg = effective(["--config", str(run_file), "--seed", "7", "--start", "-0.02,0.03",
                     "--perturb", "image.blur_px=1"], capsys)
    assert cfg["seed"] == 7 and cfg["start"] == [-0.02, 0.03]
    assert cfg["perturb"] == {"image.blur_px": 1}          # a repeatable option's list replaces the file's
    assert cfg["fault"] == ["vision-blackout@4+0.5"]       # one the command line did not give stays


def test_print_config_round_trips(run_file, tmp_path, capsys):
    first = effective(["--config", str(run_file)], capsys)
    again = tmp_path / "again.toml"
    again.write_text(to_toml(first))
    assert effective(["--config", str(again)], capsys) == first


def test_without_a_file_print_config_shows_the_defaults(capsys):
    cfg = effective([], capsys)
    assert cfg["scenario"] == "paper-test-1" and cfg["realism"] == "ideal" and "perturb" not in cfg


@pytest.mark.parametrize("text, message", [
    ("bogus = 1\n", "unknown key 'bogus'"),
    ("scenario = [\n", "not TOML"),
    ("seed = true\n", "seed: expected a value, not a boolean"),
    ("secure = 1\n", "secure must be true or false"),
    ("perturb = 3\n", "perturb must be a table"),
    ("fault = [1]\n", "fault must be a string or a list of strings"),
    ("start = {x = 1}\n", "start: expected a number, a string or a list of numbers"),
    ('[perturb]\n"no.such_key" = 1\n', "unknown realism key 'no.such_key'"),
    ('scenario = "nope"\n', "invalid choice: 'nope'"),
])
def test_a_bad_run_file_exits_2_with_one_line(tmp_path, capsys, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    code, out, err = main(["run", "--config", str(p), "--print-config"], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and message in err, err


def test_a_missing_run_file_exits_2(tmp_path, capsys):
    code, _, err = main(["run", "--config", str(tmp_path / "none.toml")], capsys)
    assert code == 2 and "no such file" in err and len(err.strip().splitlines()) == 1


def test_every_run_option_is_a_key_and_in_the_schema(capsys):
    parser = cli.build_parser().commands["run"]
    schema = json_schema(parser, "run")
    longs = {s[2:].replace("-", "_") for a in parser._actions for s in a.option_strings if s.startswith("--")}
    assert set(schema["properties"]) == longs - {"help", "config", "print_config"}
    # and a run file accepts exactly those keys (both are read from the parser, not kept by hand)
    from ballplate.run_file import _options

    assert set(_options(parser)) == set(schema["properties"])


def test_schema_command_prints_every_schema(capsys):
    code, out, err = main(["schema"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert set(doc) == {"run", "robot", "servo", "high-level", "router", "recorder"}
    assert doc["run"]["additionalProperties"] is False and "perturb" in doc["run"]["properties"]
    for name in ("robot", "servo", "high-level", "router", "recorder"):
        assert "$defs" in doc[name] or "properties" in doc[name]
    code, out, _ = main(["schema", "servo"], capsys)
    assert code == 0 and json.loads(out) == doc["servo"]


def test_file_argv_places_values_as_single_tokens(tmp_path):
    p = tmp_path / "neg.toml"
    p.write_text("start = [-0.05, -0.1]\n")
    parser = cli.build_parser().commands["run"]
    assert file_argv(p, parser) == ["--start=-0.05,-0.1"]    # a negative value is never taken for an option


def test_a_run_file_after_top_level_options(run_file, capsys):
    code, out, err = main(["--log-level", "WARNING", "run", "--config", str(run_file), "--print-config"], capsys)
    assert code == 0, err
    assert tomllib.loads(out)["seed"] == 3
