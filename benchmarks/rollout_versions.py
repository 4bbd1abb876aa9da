"""The closed loop's speed against another version of jaxwbc, alternating processes.

`benchmarks/rollout.py` times one call per process, and this machine's speed moves
1.5-2x within the hour: two versions timed minutes apart are as often compared on the
machine's drift as on their code. Here each round runs both versions, one process each,
back to back, in alternating order; each process times several calls of
`jaxwbc.sim.loop.advance` (the corridor, one `alpha_a` and operator draw per environment,
float64, the batch over the XLA devices as `benchmarks/rollout.py` runs it) and reports
their median. The ratio is taken within each round, and its median and range over the
rounds are printed.

Run (the other version as a source tree, e.g. `git worktree add /tmp/old f1772ec`):
    python benchmarks/rollout_versions.py /tmp/old [--plants kinematic mjx] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def worker(plant_name: str, batch: int, calls: int) -> None:
    import time

    from jaxwbc import runtime

    runtime.configure(host_device_count=2)
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import jaxwbc
    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.batch import batched

    try:
        from jaxwbc.sim.plants import make_plant
    except ImportError:  # versions before the plants had their own module
        from jaxwbc.sim.plant import make_plant

    robot = jaxwbc.Robot.mir100_ur10e()
    params = jaxwbc.Params.default()
    scenario = scenario_lib.builtin("corridor")
    plant = make_plant(plant_name, robot)
    keys = jax.random.split(jax.random.key(0), batch)
    batch_params = jax.vmap(lambda a: params.replace(alpha_a=a))(jnp.linspace(0.0, 20.0, batch))
    n_log = max(2, 50_000 // (batch * scenario.log_every))
    carry = batched(lambda p, k: loop.start(scenario, p, plant, k, robot))(batch_params, keys)
    advance = batched(lambda p, c: loop.advance(scenario, p, plant, c, n_log, robot)[0])
    carry = jax.block_until_ready(advance(batch_params, carry))  # compile
    rates = []
    for _ in range(calls):
        began = time.perf_counter()
        carry = jax.block_until_ready(advance(batch_params, carry))
        rates.append(batch * n_log * scenario.log_every / (time.perf_counter() - began))
    print(f"RATE {float(np.median(rates)):.1f} {jaxwbc.__file__}")


def _run(tree: pathlib.Path, plant: str, batch: int, calls: int) -> float:
    # PYTHONPATH comes before the installed package: the worker imports the tree's jaxwbc
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run(
        [sys.executable, __file__, "--worker", plant, str(batch), str(calls)],
        env=env, cwd=tree, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    line = next(s for s in out.splitlines() if s.startswith("RATE "))
    rate, path = line.split()[1:3]
    if not pathlib.Path(path).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"the worker imported jaxwbc from {path}, not from {tree}")
    return float(rate)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", type=pathlib.Path, help="source tree of the other version")
    parser.add_argument("--plants", nargs="+", default=["kinematic", "mjx"])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=4, help="timed calls per process")
    args = parser.parse_args()
    if not (args.other / "jaxwbc" / "__init__.py").is_file():
        parser.error(f"other={args.other}: not a source tree with jaxwbc/__init__.py")
    import numpy as np

    print(f"| plant | round | {args.other} | this tree | this / other |")
    print("|---|---:|---:|---:|---:|")
    summary = []
    for plant in args.plants:
        ratios = []
        for r in range(args.rounds):
            order = [(args.other, "other"), (ROOT, "this")]
            rates = {}
            for tree, name in order if r % 2 == 0 else order[::-1]:
                rates[name] = _run(tree, plant, args.batch, args.calls)
            ratios.append(rates["this"] / rates["other"])
            print(f"| {plant} | {r + 1} | {rates['other']:,.0f} | {rates['this']:,.0f} | "
                  f"{ratios[-1]:.2f} |", flush=True)  # fmt: skip
        summary.append((plant, float(np.median(ratios)), min(ratios), max(ratios)))
    print()
    for plant, median, low, high in summary:
        print(f"{plant}: this / other {median:.2f} (rounds {low:.2f}-{high:.2f}), "
              f"batch {args.batch}")  # fmt: skip


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    else:
        main()
