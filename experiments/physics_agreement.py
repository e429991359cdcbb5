"""How far C MuJoCo and MJX disagree over one control step from the same state.

  python -m experiments.physics_agreement --env arm_insert [--envs 64] [--steps 60]
      [--seed 1] [--override ...] [--out agreement]

Drives ``--envs`` episodes with the scripted expert under MJX. At every control step it steps
the same state once more with each backend (``physics=mjx`` and ``physics=mujoco``) under two
actions: the expert's, and a uniform random one in [-1, 1]. It reports, per action kind, the
median, 99th percentile and maximum over (episode, step) of the largest difference after the
step in the arm's joint positions (rad), the fingers' (m), the free bodies' positions (m) and
the observation, and of the arm joint velocities (rad/s). One control step only: differences
are not fed back, so each number is one step's disagreement, not a drift.
"""

from __future__ import annotations

import argparse
import sys

import cfjax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

import envs
from experiments import common

QUANTITIES = ("arm_qpos", "arm_qvel", "finger_qpos", "body_pos", "obs")


def _free_body_qpos(mj_model) -> np.ndarray:
  """qpos indices of the free joints' positions (x, y, z of every free body)."""
  import mujoco  # pylint: disable=import-outside-toplevel

  free = [j for j in range(mj_model.njnt) if mj_model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
  return np.array([mj_model.jnt_qposadr[j] + k for j in free for k in range(3)], int)


def _differences(env, a, b) -> dict[str, np.ndarray]:
  """Per episode, the largest |a - b| of each quantity of :data:`QUANTITIES` ([B] each)."""
  idx = env._idx  # pylint: disable=protected-access
  pa, pb = a.pipeline_state, b.pipeline_state
  worst = lambda x, y, cols: np.abs(np.asarray(x)[:, cols] - np.asarray(y)[:, cols]).max(axis=1)
  body = _free_body_qpos(env.mj_model)
  out = {
    "arm_qpos": worst(pa.qpos, pb.qpos, np.asarray(idx.arm_qpos)),
    "arm_qvel": worst(pa.qvel, pb.qvel, np.asarray(idx.arm_dof)),
    "finger_qpos": worst(pa.qpos, pb.qpos, np.asarray(idx.finger_qpos)),
    "obs": np.abs(np.asarray(a.obs) - np.asarray(b.obs)).max(axis=1),
  }
  if body.size:
    out["body_pos"] = worst(pa.qpos, pb.qpos, body)
  return out


def measure(name: str, num_envs: int, steps: int, seed: int, **overrides) -> dict:
  """The agreement statistics of env ``name`` (see the module docstring)."""
  mjx_env = envs.make(name, physics="mjx", **overrides)
  c_env = envs.make(name, physics="mujoco", **overrides)
  reset = jax.jit(jax.vmap(mjx_env.reset))
  step = {"mjx": jax.jit(jax.vmap(mjx_env.step)), "mujoco": jax.jit(jax.vmap(c_env.step))}
  expert = jax.jit(jax.vmap(mjx_env.expert))
  state = reset(jax.random.split(jax.random.PRNGKey(seed), num_envs))
  key = jax.random.PRNGKey(seed + 1)
  diffs: dict[str, dict[str, list]] = {"expert": {}, "random": {}}
  for _ in range(min(steps, mjx_env.horizon)):
    key, k_expert, k_random = jax.random.split(key, 3)
    actions = {
      "expert": expert(state, jax.random.split(k_expert, num_envs)),
      "random": jax.random.uniform(
        k_random, (num_envs, mjx_env.action_size), minval=-1.0, maxval=1.0
      ),
    }
    after = {}  # kind -> the MJX state after its action (the expert's is the next state)
    for kind, action in actions.items():
      after[kind] = step["mjx"](state, action)
      d = _differences(mjx_env, step["mujoco"](state, action), after[kind])
      for q, v in d.items():
        diffs[kind].setdefault(q, []).append(v)
    state = after["expert"]
  stats = {
    kind: {
      q: {
        "median": float(np.median(np.concatenate(v))),
        "p99": float(np.quantile(np.concatenate(v), 0.99)),
        "max": float(np.concatenate(v).max()),
      }
      for q, v in per.items()
    }
    for kind, per in diffs.items()
  }
  return {
    "env": name,
    "episodes": num_envs,
    "steps": min(steps, mjx_env.horizon),
    "seed": seed,
    "overrides": overrides,
    "expert_success_mjx": float(np.asarray(state.info["success"]).mean()),
    "differences": stats,
  }


def _table(result: dict) -> str:
  lines = [
    "| action | quantity | median | p99 | max |",
    "|---|---|---:|---:|---:|",
  ]
  for kind, per in result["differences"].items():
    for q, s in per.items():
      lines.append(f"| {kind} | {q} | {s['median']:.2e} | {s['p99']:.2e} | {s['max']:.2e} |")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.physics_agreement", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--env", default="arm_insert", choices=envs.registered())
  parser.add_argument("--envs", type=int, default=64)
  parser.add_argument("--steps", type=int, default=60)
  parser.add_argument("--seed", type=int, default=1)
  parser.add_argument(
    "--override", nargs="*", default=[], help="env config overrides NAME=VALUE (envs.parse_options)"
  )
  parser.add_argument("--out", default="", help="writes OUT.md and OUT.json")
  args = parser.parse_args(argv)
  for name in ("envs", "steps"):
    if getattr(args, name) < 1:
      parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
  try:
    overrides = envs.parse_options(args.override)
    if "physics" in overrides:
      raise ValueError("--override physics=...: this experiment runs both backends")
    envs.config_with(args.env, **overrides)
  except (ValueError, TypeError) as e:
    parser.error(str(e))
  result = {
    **measure(args.env, args.envs, args.steps, args.seed, **overrides),
    "machine": common.machine_line(),
  }
  table = _table(result)
  print(table)
  if args.out:
    command = common.command_line("experiments.physics_agreement", argv)
    common.write_outputs(
      args.out,
      {**result, "command": command},
      f"# C MuJoCo vs MJX over one control step: {args.env}\n\n{table}\n\n"
      f"Command: `{command}`\n\nMachine: {result['machine']}\n",
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
