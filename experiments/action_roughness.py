"""Which action dimensions make a policy's executed stream rough: MSD-Δa and MSD-Δ²a per dim.

``cfjax.metrics``' MSD-Δa and MSD-Δ²a sum the squared first and second differences of the
executed actions over the action dimensions, so one dimension (arm_insert's ±1 gripper, whose
expert switches in one step) can carry most of either. For each run (its final policy, or
``--stage``), on held-out episodes under ChunkFlow's executor, this splits both into their
per-dimension parts (raw action units; the parts sum to the metric), and averages over the
seeds when the run arguments are ``{seed}`` templates (``--seeds``).

  python -m experiments.action_roughness "runs/bc/nll/s{seed}" "runs/bc/beta05/s{seed}" \\
      --seeds 0,1,2 --episodes 100

Prints a Markdown table and writes ``OUT.{json,md}`` naming the machine.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from experiments import common

ORDERS = (1, 2)


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.action_roughness", description=__doc__.split("\n")[0]
  )
  parser.add_argument("runs", nargs="+", help="finished run folders (or {seed} templates)")
  parser.add_argument("--seeds", default="", help="comma-separated seeds filling {seed}")
  parser.add_argument("--episodes", type=int, default=100, help="held-out episodes per run")
  parser.add_argument(
    "--stage", default="", choices=("", "bc_final", "awac_final"), help="default: final policy"
  )
  parser.add_argument("--out", default="runs/action_roughness", help="OUT.json / OUT.md")
  return parser


def per_dimension(actions, valid, order: int):
  """``mean_t (Δ^order a_t)²`` per action dimension over the steps where the difference
  exists (all its steps valid): ``actions [B, T, A]``, ``valid [B, T]`` -> ``[A]`` numpy. The
  parts sum to ``cfjax.metrics``' ``msd<order>``."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  a, v = np.asarray(actions, np.float64), np.asarray(valid, bool)
  d, m = a, v
  for _ in range(order):
    d, m = d[:, 1:] - d[:, :-1], m[:, 1:] & m[:, :-1]
  return (np.square(d) * m[..., None]).sum((0, 1)) / max(m.sum(), 1)


def run_parts(run_dir: pathlib.Path, episodes: int, stage: str) -> dict:
  """``{"msd<n>": [per-dim part]}`` of ``run_dir``'s policy under chunkflow on ``episodes``
  held-out episodes (the run's evaluation seed)."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import evaluation, executors, finished_runs  # pylint: disable=import-outside-toplevel

  if not stage:
    stage = finished_runs.final_stage(common.run_config(run_dir))
  config, env, _, policy, _, params = finished_runs.restore_finished(run_dir, stage)
  plan = config_lib.plan(config)
  result = evaluation.evaluate(
    env,
    policy,
    params,
    executors=executors.build(config, ["chunkflow"]),
    num_envs=episodes,
    seed=plan.eval.seed,
    return_trajectories=True,
    loop=plan.loop,
  )
  traj = result.trajectories["chunkflow"]
  return {f"msd{n}": per_dimension(traj.actions, traj.valid, n).tolist() for n in ORDERS}


def markdown(table: dict, runs: list[str]) -> str:
  """``{run: {"msd<n>": [summary per dim]}}`` as one Markdown table (mean ± 95% CI)."""
  dims = len(next(iter(table.values()))["msd1"]) - 1  # the last cell is the sum
  head = "| run | metric | " + " | ".join(f"a{a}" for a in range(dims)) + " | sum |"
  lines = [head, "|---|---|" + "---:|" * (dims + 1)]
  for run in runs:
    for n in ORDERS:
      cells = " | ".join(common.format_ci(c, 5) for c in table[run][f"msd{n}"])
      lines.append(f"| {run} | MSD-Δ{'' if n == 1 else '²'}a | {cells} |")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  if args.episodes < 1:
    parser.error(f"--episodes must be >= 1, got {args.episodes}")
  try:
    seeds = common.template_seeds(args.seeds, args.runs)
  except ValueError as e:
    parser.error(str(e))
  per_seed = {
    run: [
      run_parts(pathlib.Path(run if s is None else run.format(seed=s)), args.episodes, args.stage)
      for s in seeds
    ]
    for run in args.runs
  }
  table = {
    run: {
      key: [common.summary([p[key][a] for p in parts]) for a in range(len(parts[0][key]))]
      + [common.summary([sum(p[key]) for p in parts])]
      for key in parts[0]
    }
    for run, parts in per_seed.items()
  }
  body = [
    markdown(table, list(args.runs)),
    "",
    f"{args.episodes} held-out episodes per run under chunkflow (the run's evaluation seed); "
    "each cell a dimension's part of the metric (raw action units)"
    + (f", mean ± 95% CI over seeds {seeds}." if args.seeds else " (one seed)."),
  ]
  common.publish(
    args.out,
    "experiments.action_roughness",
    argv,
    "Executed-action roughness per action dimension",
    body,
    {"table": table, "per_seed": per_seed, "args": vars(args)},
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
