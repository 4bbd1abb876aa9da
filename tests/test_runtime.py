"""The process set-up of the commands that step the controller one call at a time: the
allocator they restart on (`runtime.use_tcmalloc`) and the line that says which."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from jaxwbc import runtime

SCRIPT = textwrap.dedent("""
    import os, subprocess, sys
    from jaxwbc import runtime
    print("start", os.getpid(), sys.argv[1:], flush=True)
    runtime.use_tcmalloc()
    print("on", os.getpid(), runtime.tcmalloc_loaded(), runtime.allocator(), flush=True)
    child = [sys.executable, "-c", "from jaxwbc import runtime; print(runtime.tcmalloc_loaded())"]
    print("child", subprocess.run(child, capture_output=True, text=True).stdout.strip())
""")


def _run(tmp_path, **env):
    script = tmp_path / "restart.py"
    script.write_text(SCRIPT)
    environment = {k: v for k, v in os.environ.items() if k != runtime.SYSTEM_MALLOC} | env
    done = subprocess.run([sys.executable, str(script), "a b", "--c"], capture_output=True,
                          text=True, timeout=120, env=environment)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return [line.split(" ", 1) for line in done.stdout.splitlines()]


@pytest.mark.skipif(runtime.find_tcmalloc() is None, reason="tcmalloc is not installed here "
                    "(apt install libtcmalloc-minimal4)")  # fmt: skip
def test_a_process_restarts_on_tcmalloc_with_its_own_pid_and_arguments(tmp_path):
    lines = _run(tmp_path)
    starts = [rest for kind, rest in lines if kind == "start"]
    assert len(starts) == 2 and starts[0] == starts[1], starts  # restarted once, as it was
    assert starts[0].endswith("['a b', '--c']")
    (on,) = [rest for kind, rest in lines if kind == "on"]
    assert on == f"{starts[0].split()[0]} True malloc: tcmalloc"
    assert ["child", "True"] in lines  # what it starts runs on tcmalloc too, with no restart


def test_the_system_malloc_when_asked_for_and_no_restart(tmp_path):
    lines = _run(tmp_path, **{runtime.SYSTEM_MALLOC: "system"})
    assert [kind for kind, _ in lines] == ["start", "on", "child"]
    assert lines[1][1].split(" ", 2)[1:] == ["False", "malloc: the system's (JAXWBC_MALLOC=system)"]


def test_where_tcmalloc_is_missing_or_did_not_load_the_process_goes_on_and_says_so(monkeypatch):
    def no_restart(*args):
        raise AssertionError(f"restarted: {args}")

    monkeypatch.setattr(os, "execv", no_restart)
    monkeypatch.delenv(runtime.SYSTEM_MALLOC, raising=False)
    monkeypatch.setattr(runtime, "tcmalloc_loaded", lambda: False)
    monkeypatch.setattr(runtime, "find_tcmalloc", lambda: None)
    runtime.use_tcmalloc()
    line = runtime.allocator()
    assert line.startswith("malloc: the system's") and "apt install libtcmalloc-minimal4" in line
    # installed, preloaded, and still not loaded (a restart that did not take): no loop
    monkeypatch.setattr(runtime, "find_tcmalloc", lambda: "libtcmalloc_minimal.so.4")
    monkeypatch.setenv("JAXWBC_TCMALLOC_RESTARTED", "1")
    runtime.use_tcmalloc()
    assert "JAXWBC_TCMALLOC_RESTARTED" not in os.environ  # its own children may restart
    assert "not preloaded" in runtime.allocator()


@pytest.mark.skipif(runtime.lapack_threads() is None, reason="jaxlib's LAPACK here is not OpenBLAS")
def test_configure_runs_jaxlibs_lapack_on_one_thread():
    # In a fresh process: scipy's OpenBLAS (which jaxlib's LAPACK kernels call) on one
    # thread after `configure`, and a factorisation by jax still agrees with numpy's.
    code = textwrap.dedent("""
        import numpy as np
        from jaxwbc import runtime
        before = runtime.lapack_threads()
        runtime.configure()
        import jax, jax.numpy as jnp
        jax.config.update("jax_enable_x64", True)
        a = np.random.default_rng(0).standard_normal((40, 40)); a = a @ a.T + 40 * np.eye(40)
        error = float(np.abs(np.asarray(jnp.linalg.cholesky(a)) - np.linalg.cholesky(a)).max())
        print(before, runtime.lapack_threads(), error)
    """)
    ours = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")  # OpenBLAS's own choice, not ours
    env = {k: v for k, v in os.environ.items() if k not in ours}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    before, after, error = done.stdout.split()
    assert int(before) >= 1  # OpenBLAS's own choice (the machine's cores)
    assert int(after) == 1
    assert float(error) <= 1e-12
