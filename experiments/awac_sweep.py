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
without the leading ``--``), applied on top of the run's configuration. The variants' AWAC
checkpoints go to a temporary folder; the run folder is only read. Prints a Markdown table and
writes JSON (``--out``) naming the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time


import cfjax  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402

from experiments.bc_sweep import parse_variant  # noqa: E402
from cfjax import checkpoint as ckpt  # noqa: E402
from cfjax import evaluation, pipeline, train  # noqa: E402
from cfjax.logging_utils import RunLogger  # noqa: E402

COLUMNS = ("success", "final/block_to_target", "bjump", "msd2", "hf_ratio_delta", "seam_step_ratio")


def apply_flags(config: train.TrainConfig, flags: list[str]) -> train.TrainConfig:
  """``config`` with ``--name=value`` flags applied (typed like the config's fields)."""
  fields = {f.name for f in dataclasses.fields(config)}
  values = {}
  for flag in flags:
    name, sep, value = flag.lstrip("-").partition("=")
    name = name.replace("-", "_")
    if name not in fields or not sep:
      raise ValueError(f"variant flag {flag!r} is not --<cfjax.train flag>=<value>")
    old = getattr(config, name)
    values[name] = train._parse_bool(value) if isinstance(old, bool) else type(old)(value)  # pylint: disable=protected-access
  return dataclasses.replace(config, **values)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--run", required=True, help="run folder of python -m cfjax.train")
  parser.add_argument("--variant", action="append", default=[],
                      help="name:flag=value ... (repeatable; default one variant, the run's own)")
  parser.add_argument("--eval-envs", type=int, default=0, help="default: the run's")
  parser.add_argument("--out", default="awac_sweep.json")
  args = parser.parse_args(argv)

  base, env, demos, policy, critics, bc_params = pipeline.restore_finished(args.run, "bc_final")
  variants = [parse_variant(v) for v in (args.variant or ["run:"])]
  configs = {name: apply_flags(base, flags) for name, flags in variants}

  def evaluate(config, params):
    executor = train.executors(config)["chunkflow"]
    result = evaluation.evaluate(env, policy, params, executors={"chunkflow": executor},
                                 num_envs=args.eval_envs or config.eval_envs,
                                 seed=config.seed + train.EVAL_SEED_OFFSET,
                                 loop=train.rollout_loop(config))
    return {k: float(v) for k, v in result.table["chunkflow"].items()}

  rows = {"BC (no AWAC)": {"flags": [], **evaluate(base, bc_params)}}
  for name, config in configs.items():
    start = time.time()
    with tempfile.TemporaryDirectory(prefix="awac_sweep_") as tmp:
      with RunLogger(tmp) as log, ckpt.open_run_checkpoints(tmp, max_to_keep=1) as manager:
        params = pipeline.run_awac(config, env, policy, critics, bc_params, demos, manager, log)
      with open(os.path.join(tmp, "metrics.jsonl"), encoding="utf-8") as f:
        records = [json.loads(line) for line in f]
      rollout = [r["rollout/success"] for r in records if r["stage"] == "awac"]
    rows[name] = {"flags": dict(variants)[name], "awac_s": time.time() - start,
                  "rollout_success": rollout, **evaluate(config, params)}
    print(f"{name}: " + ", ".join(f"{k}={rows[name].get(k, float('nan')):.4g}" for k in COLUMNS),
          flush=True)

  lines = ["| variant | flags | " + " | ".join(COLUMNS) + " | AWAC rollout success per iter |",
           "|---|---|" + "---:|" * len(COLUMNS) + "---|"]
  for name, row in rows.items():
    cells = [f"{row.get(k, float('nan')):.3f}" for k in COLUMNS]
    rollout = ", ".join(f"{s:.2f}" for s in row.get("rollout_success", []))
    lines.append(f"| {name} | `{' '.join(row['flags'])}` | " + " | ".join(cells) +
                 f" | {rollout} |")
  table = "\n".join(lines)
  print(table)
  machine = {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
             "cpu_count": os.cpu_count(), "platform": platform.platform()}
  with open(args.out, "w") as f:
    json.dump({"machine": machine, "run": args.run, "rows": rows, "table": table}, f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
