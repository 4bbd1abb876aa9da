"""The command line: every expected user error is one line on stderr and exit status 2.

Each case runs the real `jaxwbc` entry point in a subprocess (the errors come before any
compile, so a case costs about the time to import jax).
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from jaxwbc import cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "run_exported.py"

SWEEP_SPEC = "[vary.beta]\nlow = 0.1\nhigh = 0.9\n"
TUNE_SPEC = 'tune = ["alpha_a"]\nsteps = 1\n'


def _files(folder: Path) -> dict[str, Path]:
    """The bad inputs of the table, written into `folder`."""
    texts = {
        "malformed.toml": "vary = [unclosed",
        "bad_value.toml": SWEEP_SPEC + "[fixed]\nbeta = 2.0\n",
        "tune.toml": TUNE_SPEC,
        "sweep.toml": SWEEP_SPEC,
        "scenario.toml": "[operator]\nwaypoints = [[1.0, 0.0]]\nspeed = -1.0\n",
        "malformed.json": '{"alpha_a": 1.0,',
        "unknown.json": json.dumps({"alpha_b": 1.0}),
        "bad_params.json": json.dumps({"admittance": {"beta": 1.5}}),
        "unknown_watchdog.toml": "[watchdog]\nforce_limt = 1\n",
    }
    paths = {}
    for name, text in texts.items():
        paths[name] = folder / name
        paths[name].write_text(text)
    (folder / "not_a_sweep").mkdir()
    paths["not_a_sweep"] = folder / "not_a_sweep"
    paths["truncated.jaxwbc"] = folder / "truncated.jaxwbc"
    header = b'{"format": "jaxwbc-controller"}'
    paths["truncated.jaxwbc"].write_bytes(
        b"JAXWBC\x00\x01" + struct.pack("<Q", 10 * len(header)) + header
    )
    return paths


# (arguments, text the one line must contain); {name} is the path of a file above.
CASES = [
    (["run", "--inject", "stale@1"], "--inject='stale@1': must be KIND@SECONDS"),
    (["run", "--robot", "nowhere"], "--robot='nowhere': must be 'sim' or MODULE:FUNCTION"),
    (["run", "--artifact", "{truncated.jaxwbc}"], "truncated artifact"),
    (["run", "--watchdog", "{unknown_watchdog.toml}"], "watchdog.force_limt=1: unknown key"),
    (["run", "--log", "{malformed.json}"], "the log exists already"),
    (["run", "--duration", "nan"], "--duration=nan: must be a finite number > 0"),
    (["run", "--watchdog", "{sweep.toml}"], "unknown table; the thresholds go in [watchdog]"),
    (["replay", "{missing.mcap}"], "missing.mcap: cannot read the log"),
    (["replay", "{malformed.json}"], "not a jaxwbc run log"),
    (["sweep", "{missing.toml}"], "missing.toml: no such sweep spec"),
    (["sweep", "{malformed.toml}"], "malformed.toml: not valid TOML"),
    (["sweep", "{bad_value.toml}"], "Params.beta=2.0: must be in (0, 1)"),
    (["sweep", "{tune.toml}"], "a tuning spec"),
    (["sweep", "{scenario.toml}"], "a scenario"),
    (["tune", "{sweep.toml}"], "run it with jaxwbc sweep"),
    (["tune", "{missing.toml}"], "missing.toml: no such tuning spec"),
    (["tune", "{tune.toml}", "--sweep", "{not_a_sweep}", "--out", "{out}"], "not_a_sweep"),
    (["simulate", "{missing.toml}"], "missing.toml"),
    (["simulate", "{scenario.toml}"], "operator.speed=-1.0: must be > 0"),
    (["simulate", "{malformed.toml}"], "malformed.toml: not valid TOML"),
    (["export", "--params", "{missing.json}"], "missing.json: no such parameter file"),
    (["export", "--params", "{malformed.json}"], "malformed.json: not valid JSON"),
    (["export", "--params", "{unknown.json}"], "Params.alpha_b"),
    (["export", "--params", "{bad_params.json}"], "Params.beta=1.5"),
    (["export", "--out", "{no_such_dir}/c.jaxwbc"], "cannot write"),
    (["run", "--pin", "first"], "a core number, auto or none"),
    (["run", "--pin", "4096"], "must be one of this process's cores"),
    (["evaluate", "{missing.toml}"], "missing.toml: no such evaluation spec"),
    (["evaluate", "{sweep.toml}"], "run it with jaxwbc sweep"),
    (["evaluate", "--params", "{unknown.json}", "--out", "{out}"], "Params.alpha_b"),
]


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("inputs")
    paths = _files(folder)
    for name in ("missing.toml", "missing.json", "missing.mcap", "no_such_dir"):
        paths[name] = folder / name
    paths["out"] = folder / "tune-out"
    return paths


def _run(argv, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "jaxwbc.cli", *argv],
        capture_output=True, text=True, timeout=300, **kwargs,
    )  # fmt: skip


@pytest.mark.parametrize(("argv", "expected"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_a_user_error_is_one_line_and_exit_2(bad_inputs, argv, expected):
    names = {key.replace(".", "_"): value for key, value in bad_inputs.items()}
    result = _run([_fill(a, names) for a in argv])
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("jaxwbc: error: ")
    assert expected in lines[0]
    assert "Traceback" not in result.stderr


def _fill(argument: str, names: dict) -> str:
    """`{file.toml}/rest` -> the path of that file, then the rest."""
    if not argument.startswith("{"):
        return argument
    name, _, rest = argument[1:].partition("}")
    return str(names[name.replace(".", "_")]) + rest


def test_debug_shows_the_traceback(bad_inputs):
    result = _run(["sweep", str(bad_inputs["malformed.toml"]), "--debug"])
    assert result.returncode != 0
    assert "Traceback" in result.stderr and "FileError" in result.stderr


def test_global_options_are_accepted_before_and_after_the_subcommand():
    parser = cli.build_parser()
    assert parser.parse_args(["--devices", "3", "sweep"]).devices == 3
    assert parser.parse_args(["sweep", "--devices", "3"]).devices == 3
    assert parser.parse_args(["sweep"]).devices is None
    assert parser.parse_args(["export", "--debug"]).debug is True
    assert parser.parse_args(["--debug", "export"]).debug is True


def test_every_option_has_a_help_text_that_shows_its_default():
    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command").choices
    for name, sub in subparsers.items():
        text = " ".join(sub.format_help().split())
        for action in sub._actions:
            if action.dest in ("help",) or not action.option_strings:
                continue
            assert action.help, f"{name} {action.option_strings} has no help"
            if action.default not in (None, False, "==SUPPRESS=="):
                assert f"default: {action.default}" in text, (name, action.dest)


def test_the_example_reports_a_truncated_artifact_in_one_line(bad_inputs, tmp_path):
    observations = tmp_path / "obs.npz"
    observations.write_bytes(b"")
    result = subprocess.run(
        [sys.executable, str(EXAMPLE), str(bad_inputs["truncated.jaxwbc"]), str(observations)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert "truncated artifact" in lines[0] and "Traceback" not in result.stderr


def test_run_pins_its_loop_to_the_last_core_by_default():
    """`jaxwbc run`'s default `--pin auto`: the last of this process's cores where it has
    two or more (the loop then has a core of its own), else unpinned; `none` unpins."""
    import os

    from jaxwbc.deploy.command import _pin

    cores = sorted(os.sched_getaffinity(0))
    assert cli.build_parser().parse_args(["run"]).pin == "auto"
    assert _pin("auto") == (cores[-1] if len(cores) >= 2 else None)
    assert _pin("none") is None and _pin(str(cores[0])) == cores[0]
