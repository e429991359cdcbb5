"""AWAC variants side by side, each fine-tuning the same BC checkpoint of a finished run.

Restores ``bc_final`` of a ``python -m cfjax.train`` run folder (its ``config.json`` and
``demos.hdf5`` rebuild the network), runs the pipeline's own AWAC stage
(``pipeline.run_awac``) once per variant from those BC parameters, and evaluates each result
with the run's ChunkFlow executor on the run's held-out resets, beside the BC policy itself.
This is how the AWAC recipe's choices (likelihood positions, KL weight, rollout noise, ...)
were measured:

  python -m experiments.awac_sweep --run runs/arm_insert-cpu-s0 \\
      --variant "committed:awac-likelihood-positions=committed" \\
      --variant "chunk:awac-likelihood-positions=chunk" --variant "beta1:beta-kl=1.0"

Variant syntax as in ``bc_sweep.py``: ``name:flag=value ...`` (``cfjax.train`` flags, with or
without the leading ``--``), applied on top of the run's configuration. The variants keep no
checkpoints; the run folder is only read. Prints a Markdown table and writes ``OUT.md`` and
``OUT.json`` (``--out``) naming the machine.
"""

from __future__ import annotations

import argparse
import sys
import time

import cfjax  # noqa: F401  (XLA flags before jax)

from cfjax import config as config_lib
from cfjax import finished_runs, pipeline
from experiments import common

COLUMNS = ("success", "final/block_to_target", "bjump", "msd2", "hf_ratio_delta", "seam_step_ratio")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.awac_sweep", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--run", required=True, help="run folder of python -m cfjax.train")
  parser.add_argument(
    "--variant",
    action="append",
    default=[],
    help="name:flag=value ... (repeatable; default one variant, the run's own)",
  )
  parser.add_argument("--eval-envs", type=int, default=0, help="default: the run's")
  parser.add_argument("--out", default="awac_sweep", help="writes OUT.md and OUT.json")
  args = parser.parse_args(argv)

  base, env, demos, policy, critics, bc_params = finished_runs.restore_finished(
    args.run, "bc_final"
  )
  try:
    variants = dict(common.parse_variant(v) for v in (args.variant or ["run:"]))
    configs = {name: common.train_config(flags, base=base) for name, flags in variants.items()}
  except ValueError as e:
    parser.error(str(e))

  def evaluate(config, params):
    plan = config_lib.plan(config).bc_eval  # chunkflow on the run's held-out resets
    result = pipeline.evaluate_run(
      plan.replace(num_envs=args.eval_envs or config.eval_envs), env, policy, params
    )
    return {k: float(v) for k, v in result.table["chunkflow"].items()}

  rows = {"BC (no AWAC)": {"flags": [], **evaluate(base, bc_params)}}
  for name, config in configs.items():
    start = time.time()
    rollout: list[float] = []

    def progress(stage, step, metrics, into=rollout):
      if stage == "awac":
        into.append(metrics["rollout/success"])

    params = pipeline.run_awac(
      config_lib.plan(config).awac, env, policy, critics, bc_params, demos, progress_fn=progress
    )
    rows[name] = {
      "flags": variants[name],
      "awac_s": time.time() - start,
      "rollout_success": rollout,
      **evaluate(config, params),
    }
    print(
      f"{name}: " + ", ".join(f"{k}={rows[name].get(k, float('nan')):.4g}" for k in COLUMNS),
      flush=True,
    )

  lines = [
    "| variant | flags | " + " | ".join(COLUMNS) + " | AWAC rollout success per iter |",
    "|---|---|" + "---:|" * len(COLUMNS) + "---|",
  ]
  for name, row in rows.items():
    cells = [f"{row.get(k, float('nan')):.3f}" for k in COLUMNS]
    rollout = ", ".join(f"{s:.2f}" for s in row.get("rollout_success", []))
    lines.append(
      f"| {name} | `{' '.join(row['flags'])}` | " + " | ".join(cells) + f" | {rollout} |"
    )
  command = common.command_line("experiments.awac_sweep", argv)
  table = "\n".join(
    lines
    + [
      "",
      "One run per variant (the run's seed).",
      "",
      f"Command: `{command}`",
      "",
      f"Machine: {common.machine_line()}",
      "",
    ]
  )
  print(table)
  common.write_outputs(args.out, {"run": args.run, "rows": rows, "command": command}, table)
  return 0


if __name__ == "__main__":
  sys.exit(main())
