"""The documentation runs: the docstrings' examples (doctest) and every command the
README shows (each parses with the CLI's own parser, and the files it names exist)."""

import doctest
import importlib
import pathlib
import re
import shlex

import pytest

from jaxwbc import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
# The modules whose docstrings carry `>>>` examples (the test below fails if one is
# added elsewhere and not listed here).
DOCTESTED = ("jaxwbc.control.controller", "jaxwbc.control.live", "jaxwbc.control.qp",
             "jaxwbc.sim.loop", "jaxwbc.sim.batch", "jaxwbc.sim.fusion")  # fmt: skip


def test_every_module_with_examples_is_doctested():
    with_examples = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for path in (ROOT / "jaxwbc").rglob("*.py")
        if ">>>" in path.read_text()
    }
    assert with_examples == set(DOCTESTED)


@pytest.mark.parametrize("name", DOCTESTED)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
    assert result.attempted > 0 or name == "jaxwbc.sim.batch"  # its example is +SKIP


def _readme_commands() -> list[str]:
    """Every `jaxwbc ...` command in the README's bash blocks (`&&` chains split)."""
    text = (ROOT / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            for part in line.split("#")[0].split("&&"):
                if part.strip().startswith("jaxwbc "):
                    commands.append(part.strip())
    return commands


def test_every_readme_command_parses_and_names_files_that_exist():
    commands = _readme_commands()
    assert len(commands) >= 8, commands
    parser = cli.build_parser()
    for command in commands:
        argv = shlex.split(command)[1:]
        try:
            args = parser.parse_args(argv)
        except SystemExit as error:  # argparse's way of refusing
            raise AssertionError(f"README command does not parse: {command}") from error
        assert args.command == argv[0], command
        for word in argv:
            if re.fullmatch(r"[\w./-]+\.(toml|json)", word):
                assert (ROOT / word).exists(), f"{command}: {word} is not in the repository"
