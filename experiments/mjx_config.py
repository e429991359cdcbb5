"""MJX configuration of an env: env steps/s and the expert's success under each solver option.

  python -m experiments.mjx_config --env arm_insert [--batch 4096] [--steps 20]
      [--episodes 1000] [--variant "it4:solver_iterations=4" ...] [--out mjx_config]

Each variant is a set of env options (``envs.make(env, **options)``, the same syntax as
``--env-options``); the default list varies one option at a time from the env's defaults:
solver iterations, line-search iterations, the friction cone, and the physics timestep against
the 10 Hz control step. Per variant: batched env steps/s under random actions (MJX unless the
variant names ``physics``; ``experiments.bench_env_throughput.bench_jax``: one compiled
``lax.scan`` of ``--steps`` control steps of ``vmap(step)``, best of ``--repeats``), and the
scripted expert's success on ``--episodes`` seeds (``envs.expert_eval.evaluate``, with its
binomial standard error). The contacts are not a variant: every geom has ``contype =
conaffinity = 0`` and only the explicit ``<pair>``s of the env's XML are checked
(docs/envs.md). Writes ``OUT.md`` and ``OUT.json``.
"""

from __future__ import annotations

import argparse
import sys

import cfjax  # noqa: F401  (XLA flags before jax)
import jax

import envs
from envs import expert_eval
from experiments import bench_env_throughput, common

DEFAULT_VARIANTS = (
  "default:",
  "iterations_2:solver_iterations=2",
  "iterations_4:solver_iterations=4",
  "iterations_10:solver_iterations=10",
  "ls_4:ls_iterations=4",
  "ls_16:ls_iterations=16",
  "elliptic:cone=elliptic",
  "timestep_0.01:timestep=0.01",
  "timestep_0.0025:timestep=0.0025",
)


def measure(env_name: str, options: dict, args) -> dict:
  """Env steps/s and expert success of ``env_name`` with ``options``."""
  options = {"physics": "mjx", **options}  # MJX's configuration unless a variant names physics
  env = envs.make(env_name, **options)
  donate = jax.default_backend() != "cpu"
  actions = bench_env_throughput.draw_actions(env, args.steps, args.batch, "random")
  speed = bench_env_throughput.bench_jax(env, actions, args.repeats, donate)
  expert = expert_eval.evaluate(
    env_name, args.episodes, min(args.batch, args.episodes), args.seed, **options
  )
  return {
    "options": options,
    "n_substeps": env.n_substeps,
    "env_steps_per_s": speed["env_steps_per_s"],
    "step_compile_s": speed["step_compile_s"],
    "obs_finite": speed["obs_finite"],
    "expert_success": expert["success_rate"],
    "expert_success_se": expert["success_stderr"],
    "expert_failed": expert["failed_rate"],
    "expert_run_s": expert["run_s"],
  }


def markdown(rows: dict, args, command: str) -> str:
  base = rows.get("default", next(iter(rows.values())))["env_steps_per_s"]
  lines = [
    f"# MJX configuration of {args.env}",
    "",
    f"Env steps/s at B = {args.batch} (random actions, best of {args.repeats}); expert "
    f"success on {args.episodes} seeds ± its binomial standard error. One run each.",
    "",
    "| variant | options | substeps | env steps/s | vs default | compile s | "
    "expert success | expert failed |",
    "|---|---|---:|---:|---:|---:|---:|---:|",
  ]
  for name, r in rows.items():
    opts = " ".join(f"{k}={v}" for k, v in r["options"].items()) or "(defaults)"
    lines.append(
      f"| {name} | `{opts}` | {r['n_substeps']} | {r['env_steps_per_s']:,.0f} | "
      f"{r['env_steps_per_s'] / base:.2f}x | {r['step_compile_s']:.1f} | "
      f"{r['expert_success']:.3f} ± {r['expert_success_se']:.3f} | "
      f"{r['expert_failed']:.3f} |"
    )
  lines += ["", f"Command: `{command}`", "", f"Machine: {common.machine_line()}", ""]
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.mjx_config", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--env", default="arm_insert", choices=envs.registered())
  parser.add_argument(
    "--variant",
    action="append",
    default=[],
    help="name:option=value ... (env options; repeatable; default: "
    + ", ".join(v.split(":")[0] for v in DEFAULT_VARIANTS)
    + ")",
  )
  parser.add_argument("--batch", type=int, default=1024)
  parser.add_argument("--steps", type=int, default=20)
  parser.add_argument("--repeats", type=int, default=2)
  parser.add_argument("--episodes", type=int, default=1000)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", default="mjx_config", help="writes OUT.md and OUT.json")
  args = parser.parse_args(argv)
  try:
    variants = {}
    for text in args.variant or DEFAULT_VARIANTS:
      name, _, options = text.partition(":")
      variants[common.parse_variant(text)[0]] = envs.parse_options(options.split())
    for options in variants.values():
      envs.config_with(args.env, **options)
  except ValueError as e:
    parser.error(str(e))
  rows = {}
  for name, options in variants.items():
    rows[name] = measure(args.env, options, args)
    print(f"{name}: {rows[name]}", flush=True)
  command = common.command_line("experiments.mjx_config", argv)
  text = markdown(rows, args, command)
  print(text)
  common.write_outputs(
    args.out, {"env": args.env, "args": vars(args), "rows": rows, "command": command}, text
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
