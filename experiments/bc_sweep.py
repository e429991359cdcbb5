"""BC variants side by side: success and distance of each over several seeds, same demos.

Every variant is a set of ``cfjax.train`` flags applied on top of a base configuration (a
preset plus ``--base`` flags); each is trained by the pipeline's own BC stage
(``pipeline.run_bc``, no checkpoints) on one set of expert demonstrations and evaluated by its
evaluation stage (``pipeline.evaluate_run``) with ChunkFlow's executor on the same held-out
resets. This is
how the training recipe's choices (normalisation, network size, history, log-std floor, ...)
were measured; the same script runs the ablations over O, L, p and the λs.

  python -m experiments.bc_sweep --env arm_insert --seeds 0,1 --base "num-demos=256" \\
      --variant "base:" --variant "p0:history-len=0" --variant "dart:demo-action-noise=0.03"

Variant syntax: ``name:flag=value flag=value`` (flags without the leading ``--`` work too).
Prints a Markdown table (mean ± 95% CI over seeds of the success rate, the final
block/tcp-to-target distance and the BC fit) and writes ``OUT.md`` and ``OUT.json`` (``--out``)
naming the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import cfjax  # noqa: F401  (XLA flags before jax)

from cfjax import config as config_lib
from cfjax import plan as plan_lib
from cfjax import data as data_lib
from cfjax import pipeline, presets
from cfjax import run_env
from experiments import common

COLUMNS = ("success", "final_distance", "bc_mae", "msd2", "bjump", "bc_s")


def train_and_eval(config: config_lib.TrainConfig, env, demos, eval_envs: int) -> dict:
  """The pipeline's BC stage on ``demos`` with ``config`` (its seed); its evaluation stage with
  the chunkflow executor on ``eval_envs`` held-out resets."""
  policy, _ = pipeline.build_networks(config, env, demos)
  plan = config_lib.plan(config)
  last: dict = {}
  start = time.time()
  params = pipeline.run_bc(
    plan.bc, policy, demos, progress_fn=lambda stage, step, metrics: last.update(metrics)
  )
  bc_s = time.time() - start
  start = time.time()
  result = pipeline.evaluate_run(plan.bc_eval.replace(num_envs=eval_envs), env, policy, params)
  row = result.table["chunkflow"]
  distance = next(
    (v for k, v in row.items() if k.startswith("final/") and k.endswith("_to_target")), float("nan")
  )
  return {
    "seed": config.seed,
    "success": row["success"],
    "final_distance": distance,
    "bc_mae": last["bc/mae"],
    "msd2": row["msd2"],
    "bjump": row["bjump"],
    "bc_s": bc_s,
    "eval_s": time.time() - start,
  }


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.bc_sweep", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--env", default="arm_insert")
  parser.add_argument("--preset", default="cpu", choices=presets.PRESETS_ORDER)
  parser.add_argument("--base", default="", help="train flags shared by every variant")
  parser.add_argument(
    "--variant",
    action="append",
    default=[],
    help="name:flag=value ... (repeatable; default one 'base:' variant)",
  )
  parser.add_argument(
    "--demos",
    default="",
    help="load demonstrations instead of the expert "
    "(default: the expert per variant's --num-demos/--demo-action-noise)",
  )
  parser.add_argument("--seeds", default="0")
  parser.add_argument("--eval-envs", type=int, default=100)
  parser.add_argument("--out", default="bc_sweep", help="writes OUT.md and OUT.json")
  args = parser.parse_args(argv)
  try:
    seeds = common.parse_seeds(args.seeds)
    variants = dict(common.parse_variant(v) for v in (args.variant or ["base:"]))
    base_flags = [f"--env={args.env}", f"--preset={args.preset}", *common.as_flags(args.base)]
    configs = {name: common.train_config(base_flags + flags) for name, flags in variants.items()}
  except ValueError as e:
    parser.error(str(e))
  env = run_env.make(next(iter(configs.values())))
  demo_sets: dict = {}

  def demos_for(config):
    # One demo set per expert setting, drawn from seed 0's stream for every variant and seed.
    token = () if args.demos else (config.num_demos, config.demo_batch, config.demo_action_noise)
    if token not in demo_sets:
      start = time.time()
      if args.demos:
        demo_sets[token] = data_lib.load_demos(args.demos, env_name=args.env)
      else:
        seed0 = dataclasses.replace(
          config_lib.plan(config).demos, key=plan_lib.stream_key(0, "demos")
        )
        demo_sets[token] = pipeline.generate(seed0, env)
      print(
        f"demos {token}: {demo_sets[token].num_episodes} episodes in {time.time() - start:.0f}s",
        flush=True,
      )
    return demo_sets[token]

  rows = {}
  for name, config in configs.items():
    demos = demos_for(config)
    runs = []
    for seed in seeds:
      run = train_and_eval(dataclasses.replace(config, seed=seed), env, demos, args.eval_envs)
      print(
        f"{name} seed {seed}: " + ", ".join(f"{k}={v:.4g}" for k, v in run.items() if k != "seed"),
        flush=True,
      )
      runs.append(run)
    rows[name] = {
      "flags": variants[name],
      "runs": runs,
      "num_demos": demos.num_episodes,
      **{key: common.summary([r[key] for r in runs]) for key in COLUMNS},
    }

  lines = [
    "| variant | flags | success | final distance (m) | BC |err| | MSD-Δ²a | Bjump | BC s |",
    "|---|---|---:|---:|---:|---:|---:|---:|",
  ]
  for name, row in rows.items():
    cells = [common.format_ci(row[key]) for key in COLUMNS]
    lines.append(f"| {name} | `{' '.join(row['flags'])}` | " + " | ".join(cells) + " |")
  command = common.command_line("experiments.bc_sweep", argv)
  table = "\n".join(
    lines
    + [
      "",
      f"Mean ± 95% CI over seeds {seeds}; {args.eval_envs} held-out episodes each.",
      "",
      f"Command: `{command}`",
      "",
      f"Machine: {common.machine_line()}",
      "",
    ]
  )
  print(table)
  common.write_outputs(
    args.out,
    {
      "env": args.env,
      "seeds": seeds,
      "eval_envs": args.eval_envs,
      "base": base_flags,
      "rows": rows,
      "command": command,
    },
    table,
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
