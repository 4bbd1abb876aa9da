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

# jaxlib 0.9-0.10 on CPU is much slower with the fusion emitters on; set before jax starts.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import numpy as np

MAGIC = b"JAXWBC\x00\x01"


def read_artifact(path: str):
    """(header, exported) after the magic, length and checksum checks."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != MAGIC:
        raise SystemExit(f"{path}: not a jaxwbc artifact")
    (length,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16 : 16 + length])
    payload = data[16 + length :]
    body = {k: v for k, v in header.items() if k != "checksum"}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    if hashlib.sha256(canonical + payload).hexdigest() != header["checksum"]:
        raise SystemExit(f"{path}: checksum mismatch, the artifact is damaged")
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
    schema = {entry["name"]: entry for entry in header["inputs"]}
    dtype = header["dtype"]
    with np.load(args.observations) as archive:
        log = {field: archive[field] for field in archive.files}
    steps = log["time"].shape[0]
    dt = 1.0 / args.rate

    inputs = {
        name: np.zeros(entry["shape"], entry["dtype"])
        for name, entry in schema.items()
        if name.startswith(("state.", "params."))
    }
    if header["variant"] == "tunable":  # the exported gains, editable here
        for name in inputs:
            if name.startswith("params."):
                inputs[name] = np.asarray(header["params"][name[7:]], dtype)
    recorded = {"wheel_speeds": [], "joint_speeds": [], "fault": [], "tank_energy": []}
    states = []
    latencies = []
    next_tick = time.perf_counter()
    for k in range(steps):
        for field in log:
            inputs[f"obs.{field}"] = log[field][k]
        inputs["reset"] = np.asarray(k == 0)
        inputs["dt"] = np.asarray(dt, dtype)
        start = time.perf_counter()
        outputs = step(inputs)
        outputs = jax.device_get(outputs)
        latencies.append(time.perf_counter() - start)
        for name, value in outputs.items():
            if name.startswith("state."):
                inputs[name] = value
        states.append({n: v for n, v in outputs.items() if n.startswith("state.")})
        recorded["wheel_speeds"].append(outputs["command.wheel_speeds"])
        recorded["joint_speeds"].append(outputs["command.joint_speeds"])
        recorded["fault"].append(outputs["info.fault"])
        recorded["tank_energy"].append(outputs["info.tank_energy"])
        next_tick += dt
        if not args.no_sleep:
            time.sleep(max(0.0, next_tick - time.perf_counter()))

    state_arrays = {name: np.stack([s[name] for s in states]) for name in states[0]}
    np.savez(args.out, **{k: np.stack(v) for k, v in recorded.items()}, **state_arrays)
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
