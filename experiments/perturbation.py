"""How fast each executor reacts: the block pushed mid-approach, on finished runs' policies.

  python -m experiments.perturbation --runs runs/seeds/project/s0 runs/seeds/project/s1 \\
      runs/seeds/project/s2 [--push-step 8] [--push-distance 0.03] [--out perturbation]

For each run folder (``python -m cfjax.train``; its ``awac_final`` checkpoint, or
``--stage bc_final``) every executor of the run is evaluated on the run's held-out resets
twice: as trained, and with arm_insert's block displaced on the floor by ``--push-distance``
at control step ``--push-step`` (before the grasp; ``envs.arm_insert`` ``push_step``), in a
direction drawn per episode. Per executor: success with and without the push, and the
re-aim time: control steps from the push until the tcp is within 1 cm (horizontally) of the
block again (episodes that never get there count as the horizon). Across runs (seeds):
mean ± 95% CI and the paired difference to ``chunkflow``. Writes ``OUT.md`` and ``OUT.json``;
each run's numbers are also kept in its folder (``perturbation-<stage>-step<k>-<d>m.json``)
and reused by later calls.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import cfjax  # noqa: F401  (XLA flags before jax)
import numpy as np

from cfjax import config as config_lib
from cfjax import executors as executors_lib
from cfjax import evaluation, fileio, finished_runs, pipeline
from cfjax import run_folder
from cfjax import run_env
from experiments import common

TCP_TO_BLOCK = slice(31, 34)  # arm_insert observation: block - tcp (docs/envs.md)
REACQUIRED_M = 0.01


def reaim_steps(traj, push_step: int) -> np.ndarray:
  """``[B]`` control steps from ``push_step`` until the tcp is within 1 cm (x, y) of the block
  (the horizon minus ``push_step`` where it never is again, or the episode ended first)."""
  obs = np.asarray(traj.observations)  # [B, T, obs]: o_t, before the action at t
  valid = np.asarray(traj.valid) > 0
  horizon = obs.shape[1]
  gap = np.linalg.norm(obs[:, :, TCP_TO_BLOCK][..., :2], axis=-1)
  after = np.arange(horizon)[None] > push_step  # o_{push_step + 1} is the first pushed one
  hit = (gap < REACQUIRED_M) & after & valid
  first = np.where(hit.any(1), hit.argmax(1), horizon)
  return (first - push_step).astype(np.float64)


def evaluate_run(
  run_dir: str, stage: str, push_step: int, push_distance: float, names: list[str] | None
) -> dict:
  """``{executor: {"success", "success_pushed", "reaim_steps", ...}}`` of one run."""
  config, env, _, policy, _, params = finished_runs.restore_finished(run_dir, stage)
  if config.env != "arm_insert":
    raise ValueError(f"the push exists on arm_insert only; {run_dir} trained {config.env!r}")
  executors = executors_lib.build(config, names)
  plan = config_lib.plan(config).eval
  # The run's own evaluation (same checkpoint, resets and code path) gives the unpushed
  # success when it is there; only the executors it lacks are evaluated again.
  stored = {}
  results = run_folder.RunFolder(run_dir).results
  if stage == "awac_final" and results.is_file():
    stored = json.loads(results.read_text(encoding="utf-8"))["final"]
  missing = {n: ex for n, ex in executors.items() if n not in stored}
  if missing:
    plain = pipeline.evaluate_run(plan.replace(executors=missing), env, policy, params)
    stored = {**stored, **plain.table}
  pushed_env = run_env.make(config, push_step=push_step, push_distance=push_distance)
  pushed = pipeline.evaluate_run(
    plan.replace(executors=executors),
    pushed_env,
    policy,
    params,
    return_trajectories=True,
    record_obs=True,
  )
  out = {}
  for name, ex in executors.items():
    reaim = reaim_steps(pushed.trajectories[name], push_step)
    out[name] = {
      "success": stored[name]["success"],
      "success_pushed": pushed.table[name]["success"],
      "reaim_steps": float(reaim.mean()),
      "prediction_age": evaluation.mean_prediction_age(ex, env.horizon),
    }
  return out


def aggregate(per_run: dict[str, dict]) -> dict:
  """Mean ± 95% CI across runs per executor and key, and the paired difference to chunkflow."""
  names = next(iter(per_run.values())).keys()
  keys = ("success", "success_pushed", "reaim_steps", "prediction_age")
  senses = {"success": +1, "success_pushed": +1, "reaim_steps": -1, "prediction_age": -1}
  table, paired = {}, {}
  for name in names:
    table[name] = {k: common.summary([r[name][k] for r in per_run.values()]) for k in keys}
    if name != "chunkflow" and "chunkflow" in names:
      paired[name] = {
        k: common.paired_difference(
          {run: r["chunkflow"][k] for run, r in per_run.items()},
          {run: r[name][k] for run, r in per_run.items()},
          senses[k],
        )
        for k in keys
      }
  return {"table": table, "chunkflow_minus": paired}


def markdown(agg: dict, runs: list[str], args) -> str:
  def cell(s):
    if "diff_mean" in s:
      s = {"mean": s["diff_mean"], "ci95": s["diff_ci95"]}
    return common.format_ci(s)

  lines = [
    f"# Push test: block moved {args.push_distance * 100:.1f} cm at step {args.push_step}",
    "",
    f"{len(runs)} runs ({args.stage}); mean ± 95% CI across runs (Student t).",
    "",
    "| executor | success | success, pushed | re-aim steps after the push | "
    "prediction age (steps) |",
    "|---|---:|---:|---:|---:|",
  ]
  for name, row in agg["table"].items():
    lines.append(
      f"| {name} | {cell(row['success'])} | {cell(row['success_pushed'])} | "
      f"{cell(row['reaim_steps'])} | {cell(row['prediction_age'])} |"
    )
  if agg["chunkflow_minus"]:
    lines += [
      "",
      "Paired over runs, chunkflow minus the executor (95% CI):",
      "",
      "| executor | Δ success | Δ success, pushed | Δ re-aim steps |",
      "|---|---:|---:|---:|",
    ]
    for name, row in agg["chunkflow_minus"].items():
      lines.append(
        f"| {name} | {cell(row['success'])} | {cell(row['success_pushed'])} | "
        f"{cell(row['reaim_steps'])} |"
      )
  lines += [
    "",
    f"Command: `{common.command_line('experiments.perturbation')}`",
    "",
    f"Machine: {common.machine_line()}",
    "",
  ]
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.perturbation", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--runs", nargs="+", required=True)
  parser.add_argument("--stage", default="awac_final", choices=("bc_final", "awac_final"))
  parser.add_argument("--push-step", type=int, default=8)
  parser.add_argument("--push-distance", type=float, default=0.03)
  parser.add_argument("--executors", default="", help="comma separated (default: the run's)")
  parser.add_argument("--out", default="perturbation")
  args = parser.parse_args(argv)
  names = [n for n in args.executors.split(",") if n] or None
  per_run = {}
  for run in args.runs:
    # Each run's result is kept in its folder, so that a table over more runs (or a killed
    # sweep) reuses the evaluations already made.
    cache = (
      pathlib.Path(run) / f"perturbation-{args.stage}-step{args.push_step}-"
      f"{args.push_distance:g}m.json"
    )
    cached = json.loads(cache.read_text()) if cache.is_file() else None
    if cached is not None and (names is None or set(names) <= set(cached)):
      per_run[run] = {n: cached[n] for n in (names or cached)}
    else:
      per_run[run] = evaluate_run(run, args.stage, args.push_step, args.push_distance, names)
      fileio.write_json_atomic(cache, per_run[run])
    print(f"{run}: {json.dumps(per_run[run])}", flush=True)
  agg = aggregate(per_run)
  text = markdown(agg, args.runs, args)
  common.write_outputs(args.out, {"per_run": per_run, **agg, "args": vars(args)}, text)
  print(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
