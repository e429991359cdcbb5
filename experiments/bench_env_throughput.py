"""Env throughput per physics backend: batched env steps/s of MJX, of C MuJoCo through the
env's host callback, and of raw ``mujoco.rollout`` without JAX, with compile times.

  python -m experiments.bench_env_throughput [--envs arm_reach,arm_insert]
      [--batch-sizes 1,256,1024,4096] [--physics mjx,mujoco] [--steps 20] [--repeats 2]
      [--mujoco-steps 300] [--threads 0] [--actions random|zero] [--out bench]
      (writes bench.md and bench.json)

For every env, backend (``--physics``, the env option) and batch size B: ``jit(vmap(reset))``
and one jitted ``lax.scan`` of ``--steps`` control steps of ``vmap(step)`` (random actions
drawn inside the scan), compiled ahead of time (compile time reported), then timed
``--repeats`` times (best run reported); the state is donated except on CPU (``--donate``).
An env step is one 10 Hz control step = ``n_substeps`` physics steps. Beside them, at every
B, raw ``mujoco.rollout`` on ``--threads`` threads (default every core) from the same reset
states with the same kind of actions and the env's joint-speed limiter applied to the
setpoints, one rollout call per control step as a closed loop needs (engine
``mujoco_rollout``): the ratio of the callback's rate to this one is the callback's overhead.
Under ``mujoco`` also the host loop's step (``mujoco_host_loop``: ``env.host_step()``, what
``cfjax.rollouts`` runs on CPU), a Python loop with no callback inside a program.
And single-thread ``mj_step`` (``--mujoco-steps``). Runs unchanged on GPU. Prints a Markdown
table and writes JSON naming the machine.
"""

from __future__ import annotations

import argparse
import os
import time

import cfjax  # noqa: F401  (XLA flags before jax)

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

import envs
from envs import common as env_common
from envs import host_physics
from experiments import common


def machine_info() -> dict:
  """``experiments.common.machine_info`` plus what this benchmark depends on."""
  return {
    **common.machine_info(),
    "jax_backend": jax.default_backend(),
    "device_count": jax.device_count(),
    "xla_flags": os.environ.get("XLA_FLAGS", ""),
  }


def make_rollout(env, batch: int, steps: int, actions: str, donate: bool):
  """jitted ``(state [B], key) -> (state, reward_sum [B])`` over ``steps`` control steps."""
  step = jax.vmap(env.step)

  def rollout(state, key):
    def body(carry, k):
      s, total = carry
      if actions == "random":
        a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
      else:
        a = jnp.zeros((batch, env.action_size))
      s = step(s, a)
      return (s, total + s.reward), None

    (state, total), _ = jax.lax.scan(body, (state, jnp.zeros(batch)), jax.random.split(key, steps))
    return state, total

  return jax.jit(rollout, donate_argnums=(0,) if donate else ())


def bench_jax(env, batch: int, steps: int, repeats: int, actions: str, donate: bool) -> dict:
  """The env's jitted batched step, on whichever physics the env steps (``env.backend``)."""
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  t0 = time.perf_counter()
  reset = jax.jit(jax.vmap(env.reset)).lower(keys).compile()
  reset_compile = time.perf_counter() - t0
  state = jax.block_until_ready(reset(keys))
  rollout = make_rollout(env, batch, steps, actions, donate)
  t0 = time.perf_counter()
  compiled = rollout.lower(state, jax.random.PRNGKey(1)).compile()
  step_compile = time.perf_counter() - t0
  state, total = jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))  # warm-up
  times = []
  for r in range(repeats):
    t0 = time.perf_counter()
    state, total = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + r)))
    times.append(time.perf_counter() - t0)
  engine = "mjx" if env.backend == "mjx" else "mujoco_callback"
  return {
    **_rate_row(env, engine, batch, steps, times, state),
    "reset_compile_s": reset_compile,
    "step_compile_s": step_compile,
    "donated": donate,
  }


def _rate_row(env, engine: str, batch: int, steps: int, times: list, state) -> dict:
  """The row of an engine that stepped ``batch`` envs ``steps`` times in each of ``times``
  (s; the best counts), ending in env ``state``."""
  best = min(times)
  return {
    "env": env.name,
    "engine": engine,
    "batch": batch,
    "steps": steps,
    "env_steps_per_s": batch * steps / best,
    "physics_steps_per_s": batch * steps * env.n_substeps / best,
    "ms_per_batched_step": 1e3 * best / steps,
    "times_s": times,
    "obs_finite": bool(jnp.all(jnp.isfinite(state.obs))),
  }


def bench_host_loop(env, batch: int, steps: int, repeats: int, actions: str) -> dict:
  """``physics=mujoco`` stepped from a Python loop as ``cfjax.rollouts``' host loop does
  (``env.host_step()``: two jitted halves around the C physics, no callback), one random
  action batch per control step drawn on the host beforehand."""
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  state = jax.jit(jax.vmap(env.reset))(keys)
  step = env.host_step()
  rng = np.random.default_rng(1)
  acts = [
    jnp.asarray(
      rng.uniform(-1, 1, (batch, env.action_size))
      if actions == "random"
      else np.zeros((batch, env.action_size)),
      jnp.float32,
    )
    for _ in range(steps)
  ]
  t0 = time.perf_counter()
  state = jax.block_until_ready(step(state, acts[0]))  # compiles both halves
  compile_s = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    for a in acts:
      state = step(state, a)
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t0)
  return {
    **_rate_row(env, "mujoco_host_loop", batch, steps, times, state),
    "step_compile_s": compile_s,
  }


def _reset_data(env) -> mujoco.MjData:
  """C MuJoCo data at the env's reset state (seed 0)."""
  m = env.mj_model
  d = mujoco.MjData(m)
  ps = jax.jit(env.reset)(jax.random.PRNGKey(0)).pipeline_state
  d.qpos[:] = np.asarray(ps.qpos)
  d.ctrl[:] = np.asarray(ps.ctrl)
  if m.nmocap:
    d.mocap_pos[:] = np.asarray(ps.mocap_pos)
    d.mocap_quat[:] = np.asarray(ps.mocap_quat)
  mujoco.mj_forward(m, d)
  return d


def _controls(env, shape: tuple[int, ...], actions: str, seed: int = 0) -> np.ndarray:
  """``[*shape, nu]`` actuator controls of random (or zero) env actions, mapped as the env
  maps them (joint targets across the joint range, the gripper open to closed)."""
  idx = env._idx  # pylint: disable=protected-access
  acts = (
    np.random.default_rng(seed).uniform(-1, 1, (*shape, env.action_size))
    if actions == "random"
    else np.zeros((*shape, env.action_size))
  )
  low, high = idx.joint_low, idx.joint_high
  ctrls = np.zeros((*shape, env.mj_model.nu))
  ctrls[..., idx.arm_ctrl] = low + (acts[..., :6] + 1) * 0.5 * (high - low)
  ctrls[..., idx.finger_ctrl] = (env_common.FINGER_OPEN * 0.5 * (1 - acts[..., 6]))[..., None]
  return ctrls


def bench_mujoco_c(env, control_steps: int, actions: str) -> dict:
  """Single-thread C MuJoCo on the env's MjModel from the env's reset state."""
  m = env.mj_model
  d = _reset_data(env)
  ctrls = _controls(env, (control_steps,), actions)
  ncon = 0
  t0 = time.perf_counter()
  for i in range(control_steps):
    d.ctrl[:] = ctrls[i]
    for _ in range(env.n_substeps):
      mujoco.mj_step(m, d)
    ncon += d.ncon
  dt = time.perf_counter() - t0
  return {
    "env": env.name,
    "engine": "mujoco_c_1thread",
    "batch": 1,
    "steps": control_steps,
    "env_steps_per_s": control_steps / dt,
    "physics_steps_per_s": control_steps * env.n_substeps / dt,
    "ms_per_batched_step": 1e3 * dt / control_steps,
    "mean_ncon": ncon / control_steps,
    "obs_finite": bool(np.all(np.isfinite(d.qpos))),
  }


def _limited_controls(env, setpoint: np.ndarray, target: np.ndarray) -> np.ndarray:
  """``[B, n_substeps, nu]`` setpoints from ``setpoint [B, nu]`` toward ``target [B, nu]``
  under the env's joint-speed limit (the arm's joints move by at most ``max_joint_speed *
  timestep`` a substep; the fingers jump), as ``envs.common.ArmEnv._physics`` computes them."""
  arm = np.asarray(env._idx.arm_ctrl)  # pylint: disable=protected-access
  max_step = env.max_joint_speed * env.mj_model.opt.timestep
  out = np.empty((target.shape[0], env.n_substeps, target.shape[1]))
  for k in range(env.n_substeps):
    new = target.copy()
    if max_step > 0:
      new[:, arm] = setpoint[:, arm] + np.clip(
        target[:, arm] - setpoint[:, arm], -max_step, max_step
      )
    out[:, k] = setpoint = new
  return out


def bench_mujoco_threads(env, batch: int, control_steps: int, actions: str, nthread: int) -> dict:
  """Raw ``mujoco.rollout`` on ``nthread`` threads, no JAX: ``batch`` episodes from the env's
  resets (seeds as :func:`bench_jax`'s), one rollout call of ``n_substeps`` per control step
  on limited setpoints toward random (or zero) targets, mocap bodies held."""
  m = env.mj_model
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  control_spec = (
    mujoco.mjtState.mjSTATE_CTRL
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
  )
  ps = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch)).pipeline_state
  state = np.concatenate(
    [np.asarray(ps.time)[:, None], np.asarray(ps.qpos), np.asarray(ps.qvel), np.asarray(ps.act)],
    axis=1,
  ).astype(np.float64)
  assert state.shape[1] == mujoco.mj_stateSize(m, spec)
  mocap = np.concatenate(
    [np.asarray(ps.mocap_pos).reshape(batch, -1), np.asarray(ps.mocap_quat).reshape(batch, -1)],
    axis=1,
  ).astype(np.float64)
  setpoint = np.asarray(ps.ctrl, np.float64)
  targets = _controls(env, (control_steps, batch), actions)
  datas = [mujoco.MjData(m) for _ in range(nthread)]
  out = np.empty((batch, env.n_substeps, state.shape[1]))
  with mujoco.rollout.Rollout(nthread=nthread) as pool:
    warm = np.zeros((batch, m.nv))
    t0 = time.perf_counter()
    for i in range(control_steps):
      ctrl = _limited_controls(env, setpoint, targets[i])
      control = np.concatenate(
        [ctrl, np.broadcast_to(mocap[:, None], (batch, env.n_substeps, mocap.shape[1]))], axis=2
      )
      pool.rollout(
        m, datas, state, control, control_spec=int(control_spec), initial_warmstart=warm, state=out
      )
      state, setpoint = out[:, -1].copy(), ctrl[:, -1]
    dt = time.perf_counter() - t0
  return {
    "env": env.name,
    "engine": "mujoco_rollout",
    "threads": nthread,
    "batch": batch,
    "steps": control_steps,
    "env_steps_per_s": batch * control_steps / dt,
    "physics_steps_per_s": batch * control_steps * env.n_substeps / dt,
    "ms_per_batched_step": 1e3 * dt / control_steps,
    "obs_finite": bool(np.all(np.isfinite(state))),
  }


def markdown(rows: list[dict], info: dict) -> str:
  lines = [
    f"Machine: {info['device']}; {info['platform']}",
    "",
    "| env | engine | batch | env steps/s | physics steps/s | ms / batched step "
    "| vs raw rollout | compile s (step) | compile s (reset) |",
    "|---|---|---:|---:|---:|---:|---:|---:|---:|",
  ]
  raw = {(r["env"], r["batch"]): r for r in rows if r["engine"] == "mujoco_rollout"}
  for r in rows:
    comp = f"{r['step_compile_s']:.1f}" if "step_compile_s" in r else "-"
    rcomp = f"{r['reset_compile_s']:.1f}" if "reset_compile_s" in r else "-"
    base = raw.get((r["env"], r["batch"]))
    ratio = f"{r['env_steps_per_s'] / base['env_steps_per_s']:.2f}" if base else "-"
    lines.append(
      f"| {r['env']} | {r['engine']} | {r['batch']} | {r['env_steps_per_s']:,.0f} | "
      f"{r['physics_steps_per_s']:,.0f} | {r['ms_per_batched_step']:.2f} | {ratio} | {comp} | "
      f"{rcomp} |"
    )
  return "\n".join(lines)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--envs", default="arm_reach,arm_insert")
  p.add_argument("--batch-sizes", default="1,256,1024,4096")
  p.add_argument(
    "--physics", default="mjx,mujoco", help="backends of the env's jitted step (env option)"
  )
  p.add_argument("--steps", type=int, default=20, help="control steps per timed run")
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument(
    "--mujoco-steps",
    type=int,
    default=300,
    help="control steps of the C MuJoCo baseline (0 to skip)",
  )
  p.add_argument(
    "--threads",
    type=int,
    default=0,
    help="threads of the raw mujoco.rollout baseline at every batch size (default: the "
    "cores this process may use, as the callback's pool; -1 to skip)",
  )
  p.add_argument("--actions", choices=("random", "zero"), default="random")
  p.add_argument(
    "--donate",
    choices=("auto", "yes", "no"),
    default="auto",
    help="donate the env state to the jitted rollout; auto = not on CPU (on the "
    "2-core CPU with jax 0.10.2 a donated B=4096 arm_reach rollout hung in a "
    "futex wait, 0%% CPU, while the undonated one ran)",
  )
  p.add_argument("--out", default=None, help="write OUT.md and OUT.json (results + machine)")
  args = p.parse_args(argv)
  names = [n for n in args.envs.split(",") if n]
  batches = [int(b) for b in args.batch_sizes.split(",") if b]
  if any(b < 1 for b in batches) or args.steps < 1 or args.repeats < 1:
    raise ValueError(
      "batch sizes, --steps and --repeats must be >= 1, got "
      f"{batches}, {args.steps}, {args.repeats}"
    )
  physics = [n for n in args.physics.split(",") if n]
  for name in physics:
    host_physics.check_physics(name)
  info = machine_info()
  donate = args.donate == "yes" or (args.donate == "auto" and jax.default_backend() != "cpu")
  rows = []
  for name in names:
    env = envs.make(name, physics="mjx")
    meta = {
      "env": name,
      "timestep": float(env.mj_model.opt.timestep),
      "n_substeps": env.n_substeps,
      "control_hz": env.control_hz,
    }
    print(
      f"# {name}: timestep {meta['timestep']} s x {meta['n_substeps']} substeps "
      f"= {1 / env.control_hz} s control step",
      flush=True,
    )
    if args.mujoco_steps > 0:
      r = bench_mujoco_c(env, args.mujoco_steps, args.actions)
      rows.append({**meta, **r})
      print(f"  C mj_step: {r['env_steps_per_s']:,.0f} env steps/s", flush=True)
    for b in batches:
      if args.threads >= 0:
        threads = args.threads or host_physics.thread_count()
        r = bench_mujoco_threads(env, b, args.steps, args.actions, threads)
        rows.append({**meta, **r})
        print(f"  raw mujoco.rollout B={b}: {r['env_steps_per_s']:,.0f} env steps/s", flush=True)
      if "mujoco" in physics:
        r = bench_host_loop(
          envs.make(name, physics="mujoco"), b, args.steps, args.repeats, args.actions
        )
        rows.append({**meta, **r})
        print(f"  mujoco_host_loop B={b}: {r['env_steps_per_s']:,.0f} env steps/s", flush=True)
      for backend in physics:
        r = bench_jax(
          envs.make(name, physics=backend), b, args.steps, args.repeats, args.actions, donate
        )
        rows.append({**meta, **r})
        print(
          f"  {r['engine']} B={b}: {r['env_steps_per_s']:,.0f} env steps/s (compile "
          f"{r['step_compile_s']:.1f} s)",
          flush=True,
        )
  table = markdown(rows, info)
  print(table)
  if args.out:
    common.write_outputs(
      args.out,
      {"machine": info, "args": vars(args), "results": rows, "markdown": table},
      table + "\n",
    )
  return rows


if __name__ == "__main__":
  main()
