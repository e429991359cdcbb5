"""Measures a scripted expert's success rate over random seeds.

  python -m envs.expert_eval --env arm_insert --episodes 1000 [--batch 250] [--seed 0]
      [--override expert_noise=0.002 ...] [--out result.json]

Episodes run in batches of ``--batch`` (vmapped), each one jitted rollout of ``env.horizon``
control steps (reset, then expert -> step under ``lax.scan``). Prints the success rate, its
binomial standard error, the mean final distance metric and the mean time to success.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import cfjax  # noqa: F401  (XLA flags before jax)

import jax
import jax.numpy as jnp
import numpy as np

import envs


def make_expert_rollout(env):
  """Returns jitted ``rollout(keys [B, 2]) -> dict of [B] arrays`` for the env's expert.

  Output keys: ``success`` (latched, at the horizon), ``failed``, ``final_distance`` (the
  env's distance metric at the horizon, where it has one), ``completed`` (a chained env's
  subtasks completed in a row), ``steps_to_success`` (first step with success; the horizon
  when never).
  """
  metrics0 = env.reset(jax.random.PRNGKey(0)).metrics
  dist_key = next((k for k in ("block_to_target", "tcp_to_target") if k in metrics0), None)

  def one(key):
    k_reset, k_expert = jax.random.split(key)
    state = env.reset(k_reset)

    def body(carry, k):
      s, first = carry
      s = env.step(s, env.expert(s, k))
      first = jnp.where((first == env.horizon) & (s.info["success"] > 0), s.info["step"], first)
      return (s, first), None

    keys = jax.random.split(k_expert, env.horizon)
    (state, first), _ = jax.lax.scan(body, (state, jnp.int32(env.horizon)), keys)
    out = {
      "success": state.info["success"],
      "failed": state.info["failed"],
      "steps_to_success": first,
    }
    if dist_key is not None:
      out["final_distance"] = state.metrics[dist_key]
    if "completed" in state.metrics:  # a chained env: subtasks completed in a row
      out["completed"] = state.metrics["completed"]
    return out

  return jax.jit(jax.vmap(one))


def evaluate(name: str, episodes: int, batch: int, seed: int = 0, **overrides) -> dict:
  """Runs ``episodes`` expert episodes of env ``name``; returns a summary dict."""
  env = envs.make(name, **overrides)
  rollout = make_expert_rollout(env)
  batch = min(batch, episodes)
  n_batches = math.ceil(episodes / batch)
  keys = jax.random.split(jax.random.PRNGKey(seed), n_batches * batch).reshape(n_batches, batch, 2)
  t0 = time.perf_counter()
  jax.block_until_ready(rollout(keys[0]))
  compile_s = time.perf_counter() - t0
  outs = []
  t0 = time.perf_counter()
  for b in range(n_batches):
    outs.append(jax.device_get(rollout(keys[b])))
  run_s = time.perf_counter() - t0
  out = {k: np.concatenate([o[k] for o in outs])[:episodes] for k in outs[0]}
  rate = float(out["success"].mean())
  ok = out["success"] > 0
  return {
    "env": name,
    "episodes": episodes,
    "seed": seed,
    "overrides": overrides,
    "success_rate": rate,
    "success_stderr": math.sqrt(max(rate * (1 - rate), 1e-12) / episodes),
    "failed_rate": float(out["failed"].mean()),
    "mean_final_distance": float(out["final_distance"].mean()) if "final_distance" in out else None,
    "mean_completed": float(out["completed"].mean()) if "completed" in out else None,
    "completed_counts": (
      np.bincount(out["completed"].astype(int), minlength=env.num_subtasks + 1).tolist()
      if "completed" in out
      else None
    ),
    "mean_steps_to_success": float(out["steps_to_success"][ok].mean()) if ok.any() else None,
    "horizon": env.horizon,
    "compile_plus_first_batch_s": compile_s,
    "run_s": run_s,
    "failed_seeds": [int(i) for i in np.nonzero(~ok)[0][:50]],
    "device": str(jax.devices()[0].device_kind),
  }


def _parse_override(text: str):
  try:
    return next(iter(envs.parse_options([text]).items()))
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"--override: {e}") from None


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--env", default="arm_insert", choices=envs.registered())
  p.add_argument("--episodes", type=int, default=1000)
  p.add_argument("--batch", type=int, default=250)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument(
    "--override",
    type=_parse_override,
    action="append",
    default=[],
    help="config override NAME=VALUE (repeatable)",
  )
  p.add_argument("--out", default=None, help="write the summary as JSON here")
  args = p.parse_args(argv)
  res = evaluate(args.env, args.episodes, args.batch, args.seed, **dict(args.override))
  print(
    f"{res['env']}: expert success {res['success_rate']:.3f} +- "
    f"{res['success_stderr']:.3f} over {res['episodes']} episodes (seed {res['seed']}); "
    f"failed {res['failed_rate']:.3f}; mean final distance "
    + ("n/a; " if res["mean_final_distance"] is None else f"{res['mean_final_distance']:.4f} m; ")
    + f"mean completed {res['mean_completed']} (episodes per count 0, 1, ...: "
    f"{res['completed_counts']}); mean steps to success "
    f"{res['mean_steps_to_success']}; compile+first batch "
    f"{res['compile_plus_first_batch_s']:.1f} s, run {res['run_s']:.1f} s on {res['device']}"
  )
  if args.out:
    with open(args.out, "w") as f:
      json.dump(res, f, indent=2)
  return res


if __name__ == "__main__":
  main()
