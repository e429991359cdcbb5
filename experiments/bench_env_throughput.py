"""Env throughput per physics backend: batched env steps/s of MJX, of C MuJoCo through the
env's host callback, and of raw ``mujoco.rollout`` without JAX, with compile times.

  python -m experiments.bench_env_throughput [--envs arm_reach,arm_insert]
      [--batch-sizes 1,256,1024,4096] [--physics mjx,mujoco] [--steps 20] [--mjx-steps 0]
      [--repeats 2] [--mujoco-steps 300] [--threads 0] [--actions random|zero] [--out bench]
      (writes bench.md and bench.json)

Every engine steps the same work: at each batch size B one ``[steps, B, A]`` array of env
actions (uniform in [-1, 1], or zero; seeded) is drawn once, and every engine runs it from the
same ``B`` reset states, each timed run starting again from those resets (``--repeats`` runs,
the best reported). So the engines meet the same contacts, and the ratio of two engines' rates
is their overhead, not a difference in the physics they happened to step. Engines:

* ``mjx`` / ``mujoco_callback``: ``jit(vmap(reset))`` and one jitted ``lax.scan`` of
  ``vmap(step)`` over the actions, on whichever physics the env steps (``--physics``, the env
  option), compiled ahead of time (compile time reported); the state is donated except on CPU
  (``--donate``). ``--mjx-steps`` runs MJX on a prefix of the actions (it is 20-40x slower).
* ``mujoco_host_loop`` (under ``mujoco``): ``env.host_step()``, what ``cfjax.rollouts`` runs on
  CPU, a Python loop with no callback inside a program.
* ``mujoco_rollout``: raw ``mujoco.rollout`` on ``--threads`` threads (default every core, as
  the callback's pool), no JAX, one rollout call per control step as a closed loop needs, on
  the setpoints the env's joint-speed limiter makes of the same actions.
* ``mujoco_c_1thread``: single-thread ``mj_step`` (``--mujoco-steps``).

An env step is one 10 Hz control step = ``n_substeps`` physics steps. Runs unchanged on GPU.
Prints a Markdown table (each engine's rate over raw ``mujoco.rollout``'s and over MJX's at
the same B) and writes JSON naming the machine.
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


def draw_actions(env, steps: int, batch: int, kind: str, seed: int = 1) -> np.ndarray:
  """``[steps, batch, action_size]`` float32 env actions every engine steps: uniform in
  ``[-1, 1]`` (``kind="random"``, seeded) or zero."""
  shape = (steps, batch, env.action_size)
  if kind == "random":
    return np.random.default_rng(seed).uniform(-1.0, 1.0, shape).astype(np.float32)
  if kind == "zero":
    return np.zeros(shape, np.float32)
  raise ValueError(f"actions must be random or zero, got {kind!r}")


def make_rollout(env, donate: bool):
  """jitted ``(state [B], actions [steps, B, A]) -> (state, reward_sum [B])``."""
  step = jax.vmap(env.step)

  def rollout(state, actions):
    def body(carry, a):
      s, total = carry
      s = step(s, a)
      return (s, total + s.reward), None

    batch = actions.shape[1]
    (state, total), _ = jax.lax.scan(body, (state, jnp.zeros(batch)), actions)
    return state, total

  return jax.jit(rollout, donate_argnums=(0,) if donate else ())


def reset_keys(batch: int) -> jax.Array:
  """The reset keys of every engine's ``batch`` episodes."""
  return jax.random.split(jax.random.PRNGKey(0), batch)


def bench_jax(env, actions: np.ndarray, repeats: int, donate: bool) -> dict:
  """The env's jitted batched step over ``actions [steps, B, A]``, on whichever physics the
  env steps (``env.backend``), each run from the same resets."""
  steps, batch = actions.shape[:2]
  keys = reset_keys(batch)
  t0 = time.perf_counter()
  reset = jax.jit(jax.vmap(env.reset)).lower(keys).compile()
  reset_compile = time.perf_counter() - t0
  acts = jnp.asarray(actions)
  state = jax.block_until_ready(reset(keys))
  t0 = time.perf_counter()
  compiled = make_rollout(env, donate).lower(state, acts).compile()
  step_compile = time.perf_counter() - t0
  jax.block_until_ready(compiled(state, acts))  # warm-up
  times = []
  for _ in range(repeats):
    state = jax.block_until_ready(reset(keys))
    t0 = time.perf_counter()
    end, _ = jax.block_until_ready(compiled(state, acts))
    times.append(time.perf_counter() - t0)
  engine = "mjx" if env.backend == "mjx" else "mujoco_callback"
  return {
    **_rate_row(env, engine, batch, steps, times, end.obs),
    "reset_compile_s": reset_compile,
    "step_compile_s": step_compile,
    "donated": donate,
  }


def _rate_row(env, engine: str, batch: int, steps: int, times: list, end) -> dict:
  """The row of an engine that stepped ``batch`` envs ``steps`` times in each of ``times``
  (s; the best counts), ending in ``end`` (observations or physics states)."""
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
    "obs_finite": bool(np.all(np.isfinite(np.asarray(end)))),
  }


def bench_host_loop(env, actions: np.ndarray, repeats: int) -> dict:
  """``physics=mujoco`` stepped over ``actions [steps, B, A]`` from a Python loop as
  ``cfjax.rollouts``' host loop does (``env.host_step()``: two jitted halves around the C
  physics, no callback), each run from the same resets."""
  steps, batch = actions.shape[:2]
  keys = reset_keys(batch)
  reset = jax.jit(jax.vmap(env.reset))
  step = env.host_step()
  acts = [jnp.asarray(a) for a in actions]
  t0 = time.perf_counter()
  jax.block_until_ready(step(reset(keys), acts[0]))  # compiles both halves
  compile_s = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    state = jax.block_until_ready(reset(keys))
    t0 = time.perf_counter()
    for a in acts:
      state = step(state, a)
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t0)
  return {
    **_rate_row(env, "mujoco_host_loop", batch, steps, times, state.obs),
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


def _controls(env, actions: np.ndarray) -> np.ndarray:
  """``[..., nu]`` actuator targets of env ``actions [..., A]``, mapped as the env maps them
  (joint targets across the joint range, the gripper open to closed)."""
  idx = env._idx  # pylint: disable=protected-access
  acts = np.asarray(actions, np.float64)
  low, high = idx.joint_low, idx.joint_high
  ctrls = np.zeros((*acts.shape[:-1], env.mj_model.nu))
  ctrls[..., idx.arm_ctrl] = low + (acts[..., :6] + 1) * 0.5 * (high - low)
  ctrls[..., idx.finger_ctrl] = (env_common.FINGER_OPEN * 0.5 * (1 - acts[..., 6]))[..., None]
  return ctrls


def bench_mujoco_c(env, control_steps: int, actions: str) -> dict:
  """Single-thread C MuJoCo on the env's MjModel from the env's reset state."""
  m = env.mj_model
  d = _reset_data(env)
  ctrls = _controls(env, draw_actions(env, control_steps, 1, actions)[:, 0])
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


class RawRollout:
  """Raw ``mujoco.rollout`` of ``batch`` envs from the resets of :func:`bench_jax`, no JAX:
  :meth:`run` steps them over ``actions [steps, B, A]``, one rollout call of ``n_substeps``
  per control step on the limited setpoints toward the actions' targets, mocap bodies held,
  and returns the final ``[B, 1 + nq + nv + na]`` physics states (time, qpos, qvel, act)."""

  def __init__(self, env, batch: int, pool: mujoco.rollout.Rollout, nthread: int):
    m = env.mj_model
    ps = jax.jit(jax.vmap(env.reset))(reset_keys(batch)).pipeline_state
    self.state0 = np.concatenate(
      [np.asarray(ps.time)[:, None], np.asarray(ps.qpos), np.asarray(ps.qvel), np.asarray(ps.act)],
      axis=1,
    ).astype(np.float64)
    assert self.state0.shape[1] == mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    self.mocap = np.concatenate(
      [np.asarray(ps.mocap_pos).reshape(batch, -1), np.asarray(ps.mocap_quat).reshape(batch, -1)],
      axis=1,
    ).astype(np.float64)
    self.setpoint0 = np.asarray(ps.ctrl, np.float64)
    self.env, self.pool = env, pool
    self.datas = [mujoco.MjData(m) for _ in range(nthread)]
    self.out = np.empty((batch, env.n_substeps, self.state0.shape[1]))
    self.warm = np.zeros((batch, m.nv))
    self.control_spec = int(
      mujoco.mjtState.mjSTATE_CTRL
      | mujoco.mjtState.mjSTATE_MOCAP_POS
      | mujoco.mjtState.mjSTATE_MOCAP_QUAT
    )

  def run(self, targets: np.ndarray) -> np.ndarray:
    """Steps the resets under ``targets [steps, B, nu]`` (:func:`_controls` of the actions)."""
    env, batch = self.env, self.state0.shape[0]
    state, setpoint = self.state0, self.setpoint0
    held = np.broadcast_to(self.mocap[:, None], (batch, env.n_substeps, self.mocap.shape[1]))
    for target in targets:
      ctrl = _limited_controls(env, setpoint, target)
      self.pool.rollout(
        env.mj_model,
        self.datas,
        state,
        np.concatenate([ctrl, held], axis=2),
        control_spec=self.control_spec,
        initial_warmstart=self.warm,
        state=self.out,
      )
      state, setpoint = self.out[:, -1].copy(), ctrl[:, -1]
    return state


def bench_mujoco_threads(env, actions: np.ndarray, repeats: int, nthread: int) -> dict:
  """:class:`RawRollout` on ``nthread`` threads over ``actions [steps, B, A]``, each timed run
  from the resets."""
  steps, batch = actions.shape[:2]
  targets = _controls(env, actions)
  times = []
  with mujoco.rollout.Rollout(nthread=nthread) as pool:
    raw = RawRollout(env, batch, pool, nthread)
    for _ in range(repeats):
      t0 = time.perf_counter()
      state = raw.run(targets)
      times.append(time.perf_counter() - t0)
  return {**_rate_row(env, "mujoco_rollout", batch, steps, times, state), "threads": nthread}


def markdown(rows: list[dict], info: dict) -> str:
  lines = [
    f"Machine: {info['device']}; {info['platform']}",
    "",
    "| env | engine | batch | steps | env steps/s | physics steps/s | ms / batched step "
    "| vs raw rollout | vs MJX | compile s (step) | compile s (reset) |",
    "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
  ]
  by_engine = lambda engine: {(r["env"], r["batch"]): r for r in rows if r["engine"] == engine}
  raw, mjx = by_engine("mujoco_rollout"), by_engine("mjx")

  def over(r, base):
    b = base.get((r["env"], r["batch"]))
    return f"{r['env_steps_per_s'] / b['env_steps_per_s']:.2f}" if b else "-"

  for r in rows:
    comp = f"{r['step_compile_s']:.1f}" if "step_compile_s" in r else "-"
    rcomp = f"{r['reset_compile_s']:.1f}" if "reset_compile_s" in r else "-"
    lines.append(
      f"| {r['env']} | {r['engine']} | {r['batch']} | {r['steps']} | "
      f"{r['env_steps_per_s']:,.0f} | {r['physics_steps_per_s']:,.0f} | "
      f"{r['ms_per_batched_step']:.2f} | {over(r, raw)} | {over(r, mjx)} | {comp} | {rcomp} |"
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
  p.add_argument(
    "--mjx-steps",
    type=int,
    default=0,
    help="control steps of MJX's timed runs, the first of the same actions (0: --steps)",
  )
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
  if any(b < 1 for b in batches) or min(args.steps, args.repeats) < 1 or args.mjx_steps < 0:
    raise ValueError(
      "batch sizes, --steps and --repeats must be >= 1 and --mjx-steps >= 0, got "
      f"{batches}, {args.steps}, {args.repeats}, {args.mjx_steps}"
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
      actions = draw_actions(env, args.steps, b, args.actions)
      if args.threads >= 0:
        threads = args.threads or host_physics.thread_count()
        r = bench_mujoco_threads(env, actions, args.repeats, threads)
        rows.append({**meta, **r})
        print(f"  raw mujoco.rollout B={b}: {r['env_steps_per_s']:,.0f} env steps/s", flush=True)
      if "mujoco" in physics:
        r = bench_host_loop(envs.make(name, physics="mujoco"), actions, args.repeats)
        rows.append({**meta, **r})
        print(f"  mujoco_host_loop B={b}: {r['env_steps_per_s']:,.0f} env steps/s", flush=True)
      for backend in physics:
        steps = (args.mjx_steps or args.steps) if backend == "mjx" else args.steps
        r = bench_jax(envs.make(name, physics=backend), actions[:steps], args.repeats, donate)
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
