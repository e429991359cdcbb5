"""Physics stability of an env under uniform random actions: diverged episodes and top speeds.

  python -m experiments.env_stability --env arm_insert --envs 64 --steps 1000 [--seed 7]
      [--override max_joint_speed=0] [--out stability.json]

Runs ``--envs`` episodes from fresh resets for ``--steps`` control steps each, stepping on past
``done`` (as a rollout does), with a new uniform action in [-1.5, 1.5] (beyond the clip range)
every step: the worst case for the arm. Counts the episodes the env's non-finite guard marked
``failed`` (MJX diverged), and reports the largest arm joint speed and, where the env has a
free block, the block's largest linear and angular speeds. ``--override`` passes env options
(``max_joint_speed=0`` turns the joint-setpoint rate limit off, the env before the fix).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cfjax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

import envs
from experiments import common


def measure(env, num_envs: int, steps: int, seed: int) -> dict:
  """Steps ``num_envs`` episodes ``steps`` times under random actions; returns the counts."""
  reset = jax.jit(jax.vmap(env.reset))
  step = jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(seed), num_envs))
  key = jax.random.PRNGKey(seed + 1)
  arm_dof = np.asarray(env._idx.arm_dof)  # pylint: disable=protected-access
  block_dof = getattr(env, "_block_dof", None)
  link = np.zeros(num_envs)
  spin = np.zeros(num_envs)
  speed = np.zeros(num_envs)
  first_failure = np.full(num_envs, -1)
  start = time.time()
  for t in range(steps):
    key, k = jax.random.split(key)
    action = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.5, maxval=1.5)
    state = step(state, action)
    qvel = np.nan_to_num(np.asarray(state.pipeline_state.qvel), nan=np.inf)
    link = np.maximum(link, np.abs(qvel[:, arm_dof]).max(1))
    if block_dof is not None:
      speed = np.maximum(speed, np.linalg.norm(qvel[:, block_dof : block_dof + 3], axis=1))
      spin = np.maximum(spin, np.linalg.norm(qvel[:, block_dof + 3 : block_dof + 6], axis=1))
    failed = np.asarray(state.info["failed"]) > 0
    first_failure[(first_failure < 0) & failed] = t
  out = {
    "episodes": num_envs,
    "steps": steps,
    "seed": seed,
    "diverged": int((first_failure >= 0).sum()),
    "diverged_at_step": sorted(int(t) for t in first_failure if t >= 0),
    "max_joint_speed_limit": float(env.max_joint_speed),
    "max_link_speed": float(link.max()),
    "seconds": time.time() - start,
  }
  if block_dof is not None:
    out.update(
      max_block_speed=float(speed.max()),
      max_block_spin=float(spin.max()),
      episodes_block_spin_over_50=int((spin > 50).sum()),
      episodes_block_spin_over_100=int((spin > 100).sum()),
    )
  return out


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.env_stability", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--env", default="arm_insert", choices=envs.registered())
  parser.add_argument("--envs", type=int, default=64)
  parser.add_argument("--steps", type=int, default=1000)
  parser.add_argument("--seed", type=int, default=7)
  parser.add_argument(
    "--override", nargs="*", default=[], help="env config overrides NAME=VALUE (envs.parse_options)"
  )
  parser.add_argument("--out", default="", help="writes OUT.md and OUT.json")
  args = parser.parse_args(argv)
  try:
    overrides = envs.parse_options(args.override)
    env = envs.make(args.env, **overrides)
  except (ValueError, SyntaxError) as e:
    parser.error(str(e))
  result = {
    "env": args.env,
    "overrides": overrides,
    **measure(env, args.envs, args.steps, args.seed),
    "machine": common.machine_line(),
  }
  text = json.dumps(result, indent=2)
  print(text)
  if args.out:
    command = common.command_line("experiments.env_stability", argv)
    common.write_outputs(
      args.out,
      {**result, "command": command},
      f"# Stability of {args.env}\n\n```json\n{text}\n```\n\nCommand: `{command}`\n",
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
