"""Closed-loop environment steps per second: jaxwbc rollouts vs native MuJoCo + NumPy/OSQP.

One environment step = one control period (2 ms): operator force, F/T reading,
controller step (admittance, CBF rows, tank row, QP), and the plant for 2 ms.

- jaxwbc: `jaxwbc.sim.loop.advance` under `jit(vmap(...))`, batch B of
  environments (per-environment operator randomisation and Params), the batch axis
  sharded over the XLA CPU devices (`--devices`, default 2: one per core), for the
  kinematic and the MJX plant, float64 throughout.
- baseline: what a user would write instead: native MuJoCo (`mujoco.mj_step`, C) with
  the same operator, the same servo loops and the same calibrated F/T reading, and the
  same controller step written in NumPy calling OSQP (`osqp` 1.x, warm-started
  `update` + `solve`, polished), in a plain Python loop, one process per core. Before
  timing, the NumPy controller is checked against `jaxwbc.step` on a recorded
  trajectory (the same observations in, the commands compared).

Run: python benchmarks/rollout.py [--devices 2] [--batches 1 64 1024 4096] [--quick]
Prints a Markdown table (paste it into docs/benchmarks.md). Numbers on a
shared 2-core machine are noisy: compare ratios from one run.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import time

import numpy as np

# ---------------------------------------------------------------------------------------
# The baseline: NumPy controller + OSQP, native MuJoCo (no jax in these functions).
# ---------------------------------------------------------------------------------------


def numpy_inputs(params, robot) -> tuple[dict, tuple, dict]:
    """Params and Robot as NumPy dicts (picklable without jax) and the static flags."""
    flags = tuple(params.get(name) for name in (
        "enable_safety", "enable_inner_cylinder", "enable_outer_cylinder",
        "enable_joint_limits", "safety_arm_only"))  # fmt: skip
    return _np_params(params), flags, _np_robot(robot)


def _np_params(params) -> dict:
    """{flat name: float64 array} of every array field of `params`."""
    return {
        name: np.asarray(value, np.float64)
        for name, value in params.flat().items()
        if not isinstance(value, bool | str)
    }


def _np_robot(robot) -> dict:
    return {
        f.name: np.asarray(getattr(robot, f.name), np.float64)
        for f in __import__("dataclasses").fields(robot)
    }


def _rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _dh(theta, d, a, alpha):
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
         [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]]
    )  # fmt: skip


def np_whole_body(robot, base_pose, q_arm):
    """NumPy port of kinematics.whole_body: p_tool, R_tool, J_m (6x8), p_arm_tool, J_arm."""
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(
            frames[-1] @ _dh(q_arm[i], robot["dh_d"][i], robot["dh_a"][i], robot["dh_alpha"][i])
        )
    flange = frames[-1]
    p_arm_tool = flange[:3, :3] @ robot["p_flange_tool"] + flange[:3, 3]
    R_arm_tool = flange[:3, :3] @ robot["R_flange_tool"]
    axes = np.stack([f[:3, 2] for f in frames[:-1]])
    origins = np.stack([f[:3, 3] for f in frames[:-1]])
    J_arm = np.concatenate([np.cross(axes, p_arm_tool[None] - origins).T, axes.T])
    R_wb = _rot_z(base_pose[2])
    R_wa = R_wb @ _rot_z(float(robot["yaw_base_arm"]))
    p_wb = np.array([base_pose[0], base_pose[1], 0.0])
    p_wa = p_wb + R_wb @ robot["p_base_arm"]
    p_tool = p_wa + R_wa @ p_arm_tool
    # base columns by the rigid-body law (equal to H J_B: the offset b drops out)
    r, L = float(robot["wheel_radius"]), float(robot["wheel_separation"])
    heading = R_wb[:, 0]
    lever = p_tool - p_wb
    J = np.zeros((6, 8))
    for col, (dv, dw) in enumerate(((r / 2, -r / L), (r / 2, r / L))):
        J[:3, col] = dv * heading + dw * np.array([-lever[1], lever[0], 0.0])
        J[5, col] = dw
    J[:3, 2:] = R_wa @ J_arm[:3]
    J[3:, 2:] = R_wa @ J_arm[3:]
    return p_tool, R_wa @ R_arm_tool, J, p_arm_tool, J_arm


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation_vector(R):
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = math.sqrt(w @ w + np.finfo(float).tiny)
    angle = math.atan2(sin, 0.5 * (np.trace(R) - 1.0))
    return w * (angle / sin if sin > 1e-6 else 1.0 + angle * angle / 6)


def _phi(a):
    """(1 - e^{-a}) / a, by its series below 1e-4 (as `admittance._phi`)."""
    return np.where(a < 1e-4, 1 - a / 2 + a * a / 6, -np.expm1(-np.maximum(a, 1e-300)) / a)


class NumpyController:
    """The controller step (jaxwbc.control.controller.step) in NumPy, QP by OSQP: the
    passive mass law with its lag and growth bound and the load's mass floor, the tank
    charged by the measured port, the speed box's and the tank floor's scaling of the
    admittance velocity, the CBF rows and the hard tank row. The default flags only (the
    per-axis law, no load compensation, no oscillation observer)."""

    def __init__(self, params: dict, flags: tuple, robot: dict, n_obstacles, pinv_threshold):
        """`params`, `robot`: NumPy dicts (see `numpy_inputs`); `flags`: the enable_* bools."""
        import osqp
        import scipy.sparse as sp

        self.p, self.flags, self.r = params, flags, robot
        self.threshold = pinv_threshold
        self.k = n_obstacles + 2 + 6
        self.n = 8 + self.k
        self.m = self.k + 1 + self.n
        self.reset()
        P = sp.diags(np.ones(self.n), format="csc")
        A = self._dense_pattern(np.ones((self.m, self.n)))
        self.solver = osqp.OSQP()
        self.solver.setup(
            P=P, q=np.zeros(self.n), A=A, l=-np.ones(self.m), u=np.ones(self.m),
            verbose=False, eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=20000,
            warm_starting=True,
        )  # fmt: skip
        self._sp = sp

    def _dense_pattern(self, A):
        import scipy.sparse as sp

        m, n = A.shape
        return sp.csc_matrix(
            (A.ravel(order="F"), np.tile(np.arange(m), n), np.arange(0, m * n + 1, m)),
            shape=(m, n),
        )

    def reset(self):
        p = self.p
        self.velocity = np.zeros(6)
        self.mass = p["mass_default"].copy()
        self.damping = p["damping_default"].copy()
        self.tank = float(p["tank_energy_init"])
        self.qdot = np.zeros(8)
        self.wrench = np.zeros(6)  # the last reading, held over the period
        self.tool = None  # the tool's pose at the last reading

    def _admittance(self, wrench, dt):
        """(velocity, mass, damping) after one step of `admittance.advance`."""
        p = self.p
        Mf, Df, v = p["mass_default"], p["damping_default"], self.velocity
        xdd = (wrench - Df * v) / Mf
        accelerating, magnitude = xdd * v >= 0, np.abs(xdd)
        D_law = np.where(accelerating, Df - p["alpha_a"] * magnitude, Df + p["alpha_d"] * magnitude)
        D_law = np.clip(D_law, p["damping_min"], p["damping_max"])
        ratio = Mf / Df
        decelerating = ratio * (1 - p["beta"] * (1 - np.exp(-p["eta"] * (D_law - Df)))) * D_law
        margin = 0.01 * Mf  # admittance.DECELERATING_MASS_MARGIN
        excess = np.maximum(decelerating - Mf, 0.0)
        decelerating = np.where(decelerating > Mf, Mf - margin * np.expm1(-excess / margin),
                                decelerating)  # fmt: skip
        floor = p["mass_min"].copy()
        load = np.minimum(p["load_mass_floor"] * self.r["load_mass"], Mf[:3])
        floor[:3] = np.maximum(floor[:3], load)
        M_law = np.clip(np.where(accelerating, ratio * D_law, decelerating), floor, p["mass_max"])
        gain = -math.expm1(-dt / max(float(p["smoothing"]), np.finfo(float).tiny))
        M_target = self.mass + gain * (M_law - self.mass)
        D = self.damping + gain * (D_law - self.damping)
        M = self.mass  # the step integrates with the previous mass
        a = D * dt / M
        velocity = np.exp(-a) * v + dt / M * _phi(a) * wrench
        steady = wrench / D
        transient = v - steady
        squared = dt * (steady**2 + 2 * steady * transient * _phi(a) + transient**2 * _phi(2 * a))
        dissipated = D * np.maximum(squared, 0.0)
        end_sq = velocity * velocity
        bounded = end_sq > np.finfo(float).tiny
        growth = 2 * dissipated / np.where(bounded, end_sq, 1.0)
        mass = np.where(bounded, np.minimum(M_target, M + growth), M_target)
        return velocity, mass, D

    def step(self, wrench, base_pose, q_arm, obstacles, mask, dt):
        p, r = self.p, self.r
        p_tool, R_tool, J, p_arm_tool, J_arm = np_whole_body(r, base_pose, q_arm)
        work = 0.0
        if self.tool is not None:
            turned = _rotation_vector(R_tool @ self.tool[1].T)
            moved = np.concatenate([p_tool - self.tool[0], turned])
            work = float(self.wrench @ moved)
        tank = min(self.tank + work, float(p["tank_energy_max"]))
        velocity, M, D = self._admittance(wrench, dt)
        # weighted damped pseudo-inverse
        w = p["qdot_weight"]
        scale = 1 / np.sqrt(w)
        Js = J * scale[None, :]
        gram = Js @ Js.T
        lam = max(self.threshold**2 - np.linalg.eigvalsh(gram)[0], 0.0)
        qdot_adm = scale * (Js.T @ np.linalg.solve(gram + lam * np.eye(6), velocity))
        speed_max = np.concatenate([np.full(2, p["wheel_speed_max"]), p["joint_speed_max"]])
        ratio = float(np.max(np.abs(qdot_adm) / speed_max))
        speed_scale = 1.0 / ratio if ratio > 1.0 else 1.0
        velocity, qdot_adm = speed_scale * velocity, speed_scale * qdot_adm
        budget = max(tank - float(p["tank_energy_min"]), 0.0)
        given = max(-dt * float(wrench @ (J @ qdot_adm)), 0.0)
        energy_scale = budget / given if given > budget else 1.0
        velocity, qdot_adm = energy_scale * velocity, energy_scale * qdot_adm
        # CBF rows: safety (full Jacobian, or the paper's arm-only row with the base's
        # motion predicted from the last wheel speeds)
        normals, lowers, uppers, weights, masks = [], [], [], [], []
        end = p_tool + R_tool @ (r["plank_length"] * r["plank_axis_tool"])
        axis = end - p_tool
        for o, on in zip(obstacles, mask, strict=True):
            s = np.clip(np.dot(o - p_tool, axis) / np.dot(axis, axis), 0.0, 1.0)
            closest = p_tool + s * axis
            offset = closest - o
            norm = math.sqrt(offset @ offset + np.finfo(float).tiny)
            n = offset / norm if norm > 1e-12 else np.zeros(3)
            d = norm - float(r["plank_half_width"])
            h = d * abs(d) - p["safety_distance"] ** 2
            J_c = J[:3] - _skew(closest - p_tool) @ J[3:]
            gain = 2 * abs(d)
            if self.flags[4]:
                base_velocity = J_c[:, :2] @ self.qdot[:2]
                J_lim = J_c.copy()
                J_lim[:, :2] = 0.0
                normals.append(gain * (n @ J_lim))
                lowers.append(-p["gain_safety"] * h + gain * np.dot(n, -base_velocity))
            else:
                normals.append(gain * (n @ J_c))
                lowers.append(-p["gain_safety"] * h)
            uppers.append(np.inf)
            weights.append(p["weight_safety"])
            masks.append(bool(on) and self.flags[0])
        x, y = p_arm_tool[0], p_arm_tool[1]
        radius_sq = x * x + y * y
        arm_row = np.concatenate([np.zeros(2), 2 * (x * J_arm[0] + y * J_arm[1])])
        h_cyl = (radius_sq - p["inner_radius"] ** 2, p["outer_radius"] ** 2 - radius_sq)
        for sign, h, gain, weight, on in (
            (1.0, h_cyl[0], p["gain_inner_cylinder"], p["weight_inner_cylinder"], self.flags[1]),
            (-1.0, h_cyl[1], p["gain_outer_cylinder"], p["weight_outer_cylinder"], self.flags[2]),
        ):
            normals.append(sign * arm_row)
            lowers.append(-gain * h)
            uppers.append(np.inf)
            weights.append(weight)
            masks.append(on)
        for j in range(6):
            row = np.zeros(8)
            row[2 + j] = 1.0
            normals.append(row)
            lowers.append(-p["gain_joint_limits"] * (q_arm[j] - p["joint_position_min"][j]))
            uppers.append(p["gain_joint_limits"] * (p["joint_position_max"][j] - q_arm[j]))
            weights.append(p["weight_joint_limits"])
            masks.append(self.flags[3])
        normals, masks = np.array(normals), np.array(masks)
        normals[~masks] = 0.0
        lowers = np.where(masks, np.array(lowers, float), -np.inf)
        uppers = np.where(masks, np.array(uppers, float), np.inf)
        k, n = self.k, self.n
        tank_normal = dt * (wrench @ J)
        A = np.zeros((self.m, n))
        A[:k, :8] = normals
        A[:k, 8:] = np.eye(k)
        A[k, :8] = tank_normal
        A[k + 1 :] = np.eye(n)
        box = np.concatenate([speed_max, np.full(k, np.inf)])
        lo = np.concatenate([lowers, [min(p["tank_energy_min"] - tank, 0.0)], -box])
        hi = np.concatenate([uppers, [np.inf], box])
        P_diag = 2 * np.concatenate([w, np.array(weights, float)])
        q = np.concatenate([-2 * w * qdot_adm, np.zeros(k)])
        self.solver.update(Px=P_diag, q=q, Ax=A.ravel(order="F"),
                           l=np.clip(lo, -1e30, 1e30), u=np.clip(hi, -1e30, 1e30))  # fmt: skip
        result = self.solver.solve()
        healthy = result.info.status_val in (1, 2)  # solved, solved inaccurate
        qdot = result.x[:8] if healthy else np.zeros(8)
        self.tank, self.wrench, self.tool = tank, wrench.copy(), (p_tool, R_tool)
        if healthy:
            self.velocity, self.mass, self.damping = velocity, M, D
        self.qdot = qdot
        return qdot


def _np_reference(waypoints, pauses, speed, start_delay, start, t):
    points = np.concatenate([start[None], waypoints])
    steps = np.diff(points, axis=0)
    durations = np.maximum(np.linalg.norm(steps, axis=1) / speed, 0.5)
    ends = start_delay + np.cumsum(durations + pauses)
    starts = ends - pauses - durations
    tau = np.clip((t - starts) / durations, 0.0, 1.0)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    ds = 30 * tau**2 * (1 - tau) ** 2 / durations
    return start + s @ steps, ds @ steps


class _quiet_stdout:
    """Silence C-level stdout (OSQP prints 'Polishing not needed' even with verbose off)."""

    def __enter__(self):
        import os
        import sys

        sys.stdout.flush()
        self.saved = os.dup(1)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)

    def __exit__(self, *exc):
        import os

        os.dup2(self.saved, 1)
        os.close(self.saved)


def scenario_numpy(scenario) -> dict:
    """What the baseline worker needs of a `Scenario`, as NumPy values (picklable)."""
    return {
        "base_pose": np.asarray(scenario.base_pose),
        "q_arm": np.asarray(scenario.q_arm),
        "waypoints": np.asarray(scenario.operator.waypoints),
        "pauses": np.asarray(scenario.operator.pauses),
        "speed": float(scenario.operator.speed),
        "start_delay": float(scenario.operator.start_delay),
        "stiffness": np.asarray(scenario.operator.stiffness),
        "damping": np.asarray(scenario.operator.damping),
        "obstacles": np.asarray(scenario.obstacles),
        "mask": np.asarray(scenario.obstacle_mask),
    }


def baseline_worker(job):
    """Closed loop in native MuJoCo + NumPy/OSQP for `steps` control steps; returns s."""
    steps, (params, flags, rb), scenario_np, pinv_threshold = job
    import mujoco

    from jaxwbc.sim import model as model_lib

    m = model_lib.load_model()
    d = mujoco.MjData(m)
    plank = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "plank")
    tool_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    end_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "plank_end")
    mass = float(m.body_mass[plank])
    ctrl = NumpyController(params, flags, rb, len(scenario_np["obstacles"]), pinv_threshold)
    d.qpos[:3] = scenario_np["base_pose"]
    d.qpos[3:9] = scenario_np["q_arm"]
    mujoco.mj_forward(m, d)
    reference = d.qpos[:9].copy()
    start = d.site_xpos[end_site].copy()
    waypoints = scenario_np["waypoints"] + np.array([0.0, 0.0, start[2]])[None]
    K, B = scenario_np["stiffness"], scenario_np["damping"]
    jac_p, jac_r = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    weight = np.array([0.0, 0.0, -9.81 * mass])
    dt = 0.002
    r, L = float(rb["wheel_radius"]), float(rb["wheel_separation"])
    began = time.perf_counter()
    for k in range(steps):
        t = k * dt
        p_end = d.site_xpos[end_site].copy()
        mujoco.mj_jacSite(m, d, jac_p, jac_r, end_site)
        v_end = jac_p @ d.qvel
        p_ref, v_ref = _np_reference(waypoints, scenario_np["pauses"], scenario_np["speed"],
                                     scenario_np["start_delay"], start, t)  # fmt: skip
        force = K * (p_ref - p_end) + B * (v_ref - v_end)
        R = d.site_xmat[tool_site].reshape(3, 3)
        com = d.xipos[plank] - d.site_xpos[tool_site]
        f = -(R @ d.sensordata[0:3]) - weight
        tau = -(R @ d.sensordata[3:6]) - np.cross(com, weight)
        wrench = np.concatenate([f, tau])
        qdot = ctrl.step(wrench, d.qpos[:3].copy(), d.qpos[3:9].copy(),
                         scenario_np["obstacles"], scenario_np["mask"], dt)  # fmt: skip
        v = r * (qdot[1] + qdot[0]) / 2
        w = r * (qdot[1] - qdot[0]) / L
        # reference integration (exact unicycle) and servo set-points, as MjxPlant
        dtheta = w * dt
        chord = v * dt * np.sinc(dtheta / (2 * np.pi))
        heading = reference[2] + dtheta / 2
        reference[:3] += [chord * math.cos(heading), chord * math.sin(heading), dtheta]
        reference[3:] += dt * qdot[2:]
        theta = d.qpos[2]
        ff = np.concatenate([[v * math.cos(theta), v * math.sin(theta), w], qdot[2:]])
        d.ctrl[:] = ff + 50.0 * (reference - d.qpos[:9])
        lever = d.site_xpos[end_site] - d.xipos[plank]
        d.xfrc_applied[plank] = np.concatenate([force, np.cross(lever, force)])
        mujoco.mj_step(m, d)
    return time.perf_counter() - began


def _quiet_worker(job):
    with _quiet_stdout():
        return baseline_worker(job)


# ---------------------------------------------------------------------------------------
# The benchmark driver (jax starts here).
# ---------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, default=2)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--plants", nargs="+", default=["kinematic", "mjx"])
    parser.add_argument("--baseline-steps", type=int, default=2000)
    parser.add_argument("--quick", action="store_true", help="fewer steps per measurement")
    args = parser.parse_args()

    from jaxwbc import runtime

    runtime.configure(host_device_count=args.devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxwbc
    from jaxwbc.control import kinematics
    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.batch import batched
    from jaxwbc.sim.plants import make_plant

    robot = jaxwbc.Robot.mir100_ur10e()
    params = jaxwbc.Params.default()
    scenario = scenario_lib.builtin("corridor")
    scenario_np = scenario_numpy(scenario)

    # 1. like for like: the NumPy/OSQP controller vs jaxwbc.step on a recorded trajectory
    recorded = scenario.replace(duration=4.0, log_every=1)
    _, log = jax.jit(loop.rollout)(recorded, params, make_plant("mjx", robot))
    log = jax.tree.map(np.asarray, log)
    inputs = numpy_inputs(params, robot)
    ctrl = NumpyController(*inputs, 4, kinematics.PINV_THRESHOLD)
    worst = 0.0
    with _quiet_stdout():
        for i in range(log.time.shape[0]):
            qdot = ctrl.step(log.wrench[i], log.base_pose[i], log.q_arm[i],
                             scenario_np["obstacles"], scenario_np["mask"], 0.002)  # fmt: skip
            worst = max(worst, float(np.max(np.abs(qdot - log.qdot[i]))))
    print(f"baseline check: max |qdot_numpy - qdot_jaxwbc| over {log.time.shape[0]} recorded "
          f"steps (MJX plant, corridor): {worst:.2e} rad/s")  # fmt: skip

    # 2. baseline throughput: one process per core
    jobs = [(args.baseline_steps, inputs, scenario_np, kinematics.PINV_THRESHOLD)] * 2
    with _quiet_stdout():
        baseline_worker((50, *jobs[0][1:]))  # import and warm-up
        single = baseline_worker(jobs[0])
        with multiprocessing.get_context("spawn").Pool(2) as pool:
            # each worker times its own loop (process start and imports excluded)
            elapsed = pool.map(_quiet_worker, jobs)
    baseline_rate = 2 * args.baseline_steps / max(elapsed)
    print(f"baseline: {args.baseline_steps / single:.0f} steps/s in one process, "
          f"{baseline_rate:.0f} steps/s on 2 processes")  # fmt: skip

    # 3. jaxwbc rollouts
    devices = jax.devices()
    rows = []
    for plant_name in args.plants:
        plant = make_plant(plant_name, robot)
        for batch in args.batches:
            budget = 100_000 if args.quick else 300_000  # env-steps per measurement
            n_log = max(2, min(200, budget // (batch * scenario.log_every)))
            keys = jax.random.split(jax.random.key(0), batch)
            alphas = jnp.linspace(0.0, 20.0, batch)
            batch_params = jax.vmap(lambda a: params.replace(alpha_a=a))(alphas)
            use = devices if batch % len(devices) == 0 else devices[:1]
            start = batched(lambda p, k, pl=plant: loop.start(scenario, p, pl, k, robot), use)
            advance = batched(
                lambda p, c, pl=plant, n=n_log: loop.advance(scenario, p, pl, c, n, robot)[0],
                use,
            )
            carry = jax.block_until_ready(start(batch_params, keys))
            began = time.perf_counter()
            carry = jax.block_until_ready(advance(batch_params, carry))  # compile + run
            compile_s = time.perf_counter() - began
            began = time.perf_counter()
            carry = jax.block_until_ready(advance(batch_params, carry))
            run_s = time.perf_counter() - began
            steps = batch * n_log * scenario.log_every
            rate = steps / run_s
            faults = int(np.sum(np.asarray(carry.accumulators.faults)))
            rows.append((plant_name, batch, rate, rate / baseline_rate, compile_s, faults))
            print(f"{plant_name:9s} batch {batch:5d}: {rate:10.0f} env-steps/s "
                  f"({rate / baseline_rate:6.2f}x baseline), compile+first {compile_s:.1f} s, "
                  f"QP faults {faults}", flush=True)  # fmt: skip

    print()
    print(f"| plant | batch | env-steps/s | vs baseline ({baseline_rate:.0f}/s on 2 procs) |")
    print("|---|---:|---:|---:|")
    for plant_name, batch, rate, ratio, _, _ in rows:
        print(f"| {plant_name} | {batch} | {rate:,.0f} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
