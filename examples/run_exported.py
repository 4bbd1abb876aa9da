"""Run an exported jaxwbc controller at 500 Hz with nothing but jax and numpy.

    python examples/run_exported.py controller.jaxwbc observations.npz [--out commands.npz]
                                    [--rate 500] [--no-sleep]

The observation log is an .npz with one array per observation field, each with a
leading time axis: wrench (T, 6), base_pose (T, 3), q_arm (T, 6), obstacles (T, k, 3),
obstacle_velocities (T, k, 3), obstacle_mask (T, k), time (T,). On a robot, replace
`observations[k]` by the sensor reading and send `command.*` to the drives.

This file deliberately does not import jaxwbc: the artifact format (magic, header
length, JSON header, jax.export payload; see jaxwbc/export.py) is read here directly.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import sys
import time

# First of all, the allocator: a call of the step allocates and frees its buffers, and
# with gperftools' tcmalloc it runs about 1.5x faster than with glibc's malloc. A process
# picks its allocator when it starts, so start again with it preloaded where installed
# (`apt install libtcmalloc-minimal4`; JAXWBC_MALLOC=system keeps the system's).
_restarted = os.environ.pop("_RUN_EXPORTED_RESTARTED", "")
if os.environ.get("JAXWBC_MALLOC") != "system" and not _restarted:
    import ctypes.util

    _tcmalloc = ctypes.util.find_library("tcmalloc_minimal")
    with open("/proc/self/maps") as _maps:
        _loaded = any("libtcmalloc" in line for line in _maps)
    if _tcmalloc and not _loaded:
        os.environ["LD_PRELOAD"] = f"{_tcmalloc} {os.environ.get('LD_PRELOAD', '')}".strip()
        os.environ["_RUN_EXPORTED_RESTARTED"] = "1"
        os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])
    if not _tcmalloc:
        print("run_exported: note: tcmalloc is not installed; the step runs about 1.5x "
              "slower with the system's malloc", file=sys.stderr)  # fmt: skip

# Before jax starts: the exported step is one while loop, which XLA:CPU runs in-line, as
# one kernel, when its state is under this bound (the default, 1 KiB, is below it); the
# fusion-emitter switch is the one jaxwbc sets for MJX (measured harmless here). The same
# flags as `jaxwbc.runtime.configure(in_line=True)`. Pin a real-time loop to one core
# (`taskset -c 1 python ...`).
os.environ["XLA_FLAGS"] = " ".join([
    os.environ.get("XLA_FLAGS", ""), "--xla_cpu_use_fusion_emitters=false",
    "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=100000000",
])  # fmt: skip
import jax  # noqa: E402
import numpy as np  # noqa: E402

# one call a period, waited for at once: no hand-over to a dispatch thread
jax.config.update("jax_cpu_enable_async_dispatch", False)

MAGIC = b"JAXWBC\x00\x01"


def fail(message: str):
    """One line on stderr and exit status 2, as for any bad input."""
    print(f"run_exported: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def read_artifact(path: str):
    """(header, exported) after the magic, length and checksum checks."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as error:
        fail(f"{path}: {error.strerror}")
    if len(data) < 16 or data[:8] != MAGIC:
        fail(f"{path}: not a jaxwbc artifact (bad magic or shorter than 16 bytes)")
    (length,) = struct.unpack("<Q", data[8:16])
    if len(data) < 16 + length:
        fail(f"{path}: truncated artifact: header needs {length} bytes, {len(data) - 16} present")
    try:
        header = json.loads(data[16 : 16 + length])
    except ValueError:
        fail(f"{path}: damaged artifact: the header is not JSON")
    payload = data[16 + length :]
    if len(payload) != header.get("payload_bytes"):
        fail(
            f"{path}: truncated artifact: payload has {len(payload)} bytes, "
            f"header says {header.get('payload_bytes')}"
        )
    body = {k: v for k, v in header.items() if k != "checksum"}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    if hashlib.sha256(canonical + payload).hexdigest() != header.get("checksum"):
        fail(f"{path}: damaged artifact: checksum mismatch")
    if header["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    # jaxlib binds its LAPACK kernels when it first lowers a linear-algebra op; a
    # deserialised module lowers none, and its Cholesky/eigh calls would crash.
    jax.jit(jax.numpy.linalg.cholesky).lower(jax.numpy.eye(2))
    return header, jax.export.deserialize(bytearray(payload))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("artifact")
    parser.add_argument("observations")
    parser.add_argument("--out", default="commands.npz")
    parser.add_argument("--rate", type=float, default=500.0, help="control rate, Hz")
    parser.add_argument("--no-sleep", action="store_true", help="run as fast as possible")
    args = parser.parse_args(argv)

    header, exported = read_artifact(args.artifact)
    step = jax.jit(exported.call)
    vectors = header["vectors"]
    dtype = np.dtype(header["dtype"])
    try:
        with np.load(args.observations) as archive:
            log = {field: archive[field] for field in archive.files}
    except (OSError, ValueError) as error:
        fail(f"{args.observations}: cannot read the observation log ({error})")
    steps = log["time"].shape[0]
    dt = 1.0 / args.rate

    def where(vector, name):  # the slice of `vector` that holds the array `name`
        field = next(f for f in vectors[vector]["fields"] if f["name"] == name)
        return slice(field["offset"], field["offset"] + int(np.prod(field["shape"])))

    inputs = np.zeros(vectors["input"]["size"], dtype)
    obs_slices = {name: where("input", f"obs.{name}") for name in log}
    reset, dt_slot = where("input", "reset"), where("input", "dt")
    outputs_wanted = ["command.wheel_speeds", "command.joint_speeds", "info.fault",
                      "info.tank_energy"]  # fmt: skip
    out_slices = {name: where("output", name) for name in outputs_wanted}
    extra = ()
    if header["variant"] == "tunable":  # the exported gains, editable here
        # "params.admittance.alpha_a" is header["params"]["admittance"]["alpha_a"]
        def exported_value(name):
            group, field = name.split(".")[1:]
            return np.ravel(header["params"][group][field])

        params = np.concatenate(
            [exported_value(f["name"]) for f in vectors["params"]["fields"]]
        ).astype(dtype)
        extra = (params,)
    # committed to the device from the start, as every later state is: an uncommitted
    # first state would be a second jit cache entry (a second compile at step 1)
    state = jax.device_put(np.zeros(vectors["state"]["size"], dtype), jax.devices()[0])
    recorded = {name.split(".")[1]: [] for name in outputs_wanted}
    states, latencies = [], []
    next_tick = time.perf_counter()
    for k in range(steps):
        start = time.perf_counter()
        for name, slot in obs_slices.items():
            inputs[slot] = np.ravel(log[name][k])
        inputs[reset] = 1.0 if k == 0 else 0.0
        inputs[dt_slot] = dt
        state, output = step(inputs, state, *extra)
        output = np.asarray(output)  # the one transfer back: command and diagnostics
        latencies.append(time.perf_counter() - start)
        for name, slot in out_slices.items():
            recorded[name.split(".")[1]].append(output[slot])
        states.append(state)
        next_tick += dt
        if not args.no_sleep:
            time.sleep(max(0.0, next_tick - time.perf_counter()))

    recorded["fault"] = [np.round(f).astype(np.int32) for f in recorded["fault"]]
    np.savez(args.out, **{k: np.stack(v) for k, v in recorded.items()}, state=np.stack(states))
    warm = np.asarray(latencies[1:]) * 1e6
    print(
        f"{steps} steps at {args.rate:g} Hz: median {np.median(warm):.0f} us, "
        f"p99 {np.percentile(warm, 99):.0f} us per step; jaxwbc imported: "
        f"{'jaxwbc' in sys.modules}"
    )
    assert "jaxwbc" not in sys.modules, "the exported controller must run without jaxwbc"
    return 0


if __name__ == "__main__":
    sys.exit(main())
