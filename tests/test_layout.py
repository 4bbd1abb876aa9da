"""The package's layout rules, checked on its source: one helper per piece of
infrastructure, only public APIs of dependencies, the controller free of mujoco."""

from __future__ import annotations

import re
from pathlib import Path

import jaxwbc

PACKAGE = Path(jaxwbc.__file__).resolve().parent
SOURCES = {path.relative_to(PACKAGE).as_posix(): path.read_text() for path in PACKAGE.rglob("*.py")}


def _users(pattern: str) -> set[str]:
    return {name for name, text in SOURCES.items() if re.search(pattern, text)}


def test_every_durable_write_goes_through_one_helper():
    assert _users(r"os\.replace|os\.fsync|\.replace\(path\)") == {"files.py"}
    assert _users(r"\.write_text\(|\.write_bytes\(|np\.savez") <= {"files.py"}


def test_user_files_are_parsed_in_one_place():
    assert _users(r"tomllib\.loads") == {"files.py"}
    # the artifact's own header is framing, not a user file
    assert _users(r"json\.loads") <= {"files.py", "export/artifact.py"}


def test_only_the_public_mjx_api_and_no_mujoco_in_the_controller():
    assert not _users(r"mjx\._src|mjx import _src")
    assert not {
        name for name in _users(r"import mujoco|from mujoco") if name.startswith("control/")
    }


def test_public_names_resolve_and_are_not_shadowed_by_submodules():
    import jaxwbc.export
    import jaxwbc.sim.loop  # importing a submodule must not rebind a public name
    from jaxwbc import sim

    for name in jaxwbc.__all__:
        assert getattr(jaxwbc, name) is not None
    for name in sim.__all__:
        assert getattr(sim, name) is not None
    assert callable(sim.rollout) and not isinstance(sim.rollout, type(jaxwbc))
    assert callable(jaxwbc.export.export)
