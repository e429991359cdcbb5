"""BC variants side by side: success and distance of each over several seeds, same demos.

Every variant is a set of ``cfjax.train`` flags applied on top of a base configuration (a
preset plus ``--base`` flags); each is trained by the pipeline's own pieces
(``pipeline.build_networks``, ``train._bc_config``, ``bc.make_bc_update``) on one set of expert
demonstrations and evaluated with ChunkFlow's executor on the same held-out resets. This is
how the training recipe's choices (normalisation, network size, history, log-std floor, ...)
were measured; the same script runs the ablations over O, L, p and the λs.

  python -m experiments.bc_sweep --env arm_insert --seeds 0,1 --base "num-demos=256" \\
      --variant "base:" --variant "p0:history-len=0" --variant "dart:demo-action-noise=0.03"

Variant syntax: ``name:flag=value flag=value`` (flags without the leading ``--`` work too).
Prints a Markdown table (mean ± s.e.m. over seeds of the success rate, the final
block/tcp-to-target distance and the BC fit) and writes JSON (``--out``) naming the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time


import cfjax  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from cfjax import bc as bc_lib  # noqa: E402
from cfjax import data as data_lib  # noqa: E402
from cfjax import evaluation, pipeline, train  # noqa: E402


def parse_variant(text: str) -> tuple[str, list[str]]:
  """``"name:flag=v flag2=w"`` -> ``("name", ["--flag=v", "--flag2=w"])``."""
  if ":" not in text:
    raise ValueError(f"--variant must look like 'name:flag=value ...', got {text!r}")
  name, flags = text.split(":", 1)
  if not name:
    raise ValueError(f"--variant needs a name before ':', got {text!r}")
  return name, ["--" + f.lstrip("-") for f in shlex.split(flags)]


def train_and_eval(config: train.TrainConfig, env, demos, seed: int, eval_envs: int,
                   eval_seed: int) -> dict:
  """BC on ``demos`` with ``config`` and ``seed``; ChunkFlow evaluation on held-out resets."""
  policy, _ = pipeline.build_networks(config, env, demos)
  bc_config = train._bc_config(config)  # pylint: disable=protected-access
  state = bc_lib.init_bc_state(policy, jax.random.fold_in(jax.random.PRNGKey(seed), 2),
                               bc_config)
  update = bc_lib.make_bc_update(policy, config.spec, bc_config)
  demos_jax = demos.as_jax()
  key = jax.random.fold_in(jax.random.PRNGKey(seed), 3)
  start = time.time()
  while int(state.step) < config.bc_steps:
    state, metrics = update(state, demos_jax, jax.random.fold_in(key, int(state.step)))
  bc_s = time.time() - start
  fit = float(metrics["bc/mean_abs_err"])
  start = time.time()
  result = evaluation.evaluate(env, policy, state.params,
                               executors={"chunkflow": train.executors(config)["chunkflow"]},
                               num_envs=eval_envs, seed=eval_seed, loop=train.rollout_loop(config))
  row = result.table["chunkflow"]
  distance = next((v for k, v in row.items() if k.startswith("final/") and k.endswith(
      "_to_target")), float("nan"))
  return {"seed": seed, "success": row["success"], "final_distance": distance,
          "bc_mean_abs_err": fit, "msd2": row["msd2"], "bjump": row["bjump"],
          "bc_s": bc_s, "eval_s": time.time() - start}


def _mean_sem(values):
  values = np.asarray(values, float)
  sem = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
  return float(values.mean()), float(sem)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--env", default="arm_insert")
  parser.add_argument("--preset", default="cpu", choices=train.PRESETS_ORDER)
  parser.add_argument("--base", default="", help="train flags shared by every variant")
  parser.add_argument("--variant", action="append", default=[],
                      help="name:flag=value ... (repeatable; default one 'base:' variant)")
  parser.add_argument("--demos", default="", help="load demonstrations instead of the expert "
                      "(default: the expert per variant's --num-demos/--demo-action-noise)")
  parser.add_argument("--seeds", default="0")
  parser.add_argument("--eval-envs", type=int, default=100)
  parser.add_argument("--out", default="bc_sweep.json")
  args = parser.parse_args(argv)

  seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
  variants = [parse_variant(v) for v in (args.variant or ["base:"])]
  base_flags = [f"--env={args.env}", f"--preset={args.preset}"] + [
      "--" + f.lstrip("-") for f in shlex.split(args.base)]
  configs = {name: train.config_from_args(base_flags + flags) for name, flags in variants}
  env = envs.make(args.env)
  demo_sets = {}

  def demos_for(config):
    token = (config.num_demos, config.demo_batch, config.demo_action_noise)
    if args.demos:
      token = ()
    if token not in demo_sets:
      start = time.time()
      if args.demos:
        demo_sets[token] = data_lib.load_demos(args.demos, env_name=args.env)
      else:
        demo_sets[token] = pipeline.generate(
            config, env, jax.random.fold_in(jax.random.PRNGKey(0), 1))
      print(f"demos {token}: {demo_sets[token].num_episodes} episodes in "
            f"{time.time() - start:.0f}s", flush=True)
    return demo_sets[token]

  rows = {}
  for name, config in configs.items():
    demos = demos_for(config)
    runs = []
    for seed in seeds:
      run = train_and_eval(config, env, demos, seed, args.eval_envs,
                           seed + train.EVAL_SEED_OFFSET)
      print(f"{name} seed {seed}: " + ", ".join(f"{k}={v:.4g}" for k, v in run.items()
                                                if k != "seed"), flush=True)
      runs.append(run)
    rows[name] = {"flags": dict(variants)[name], "runs": runs,
                  "num_demos": demos.num_episodes}

  lines = ["| variant | flags | success | final distance (m) | BC |err| | MSD-Δ²a | Bjump | "
           "BC s |", "|---|---|---:|---:|---:|---:|---:|---:|"]
  for name, row in rows.items():
    cells = []
    for key in ("success", "final_distance", "bc_mean_abs_err", "msd2", "bjump", "bc_s"):
      mean, sem = _mean_sem([r[key] for r in row["runs"]])
      cells.append(f"{mean:.3f}" + ("" if np.isnan(sem) else f" ± {sem:.3f}"))
    lines.append(f"| {name} | `{' '.join(row['flags'])}` | " + " | ".join(cells) + " |")
  table = "\n".join(lines)
  print(table)
  machine = {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
             "cpu_count": os.cpu_count(), "platform": platform.platform()}
  with open(args.out, "w") as f:
    json.dump({"machine": machine, "env": args.env, "seeds": seeds, "eval_envs": args.eval_envs,
               "base": base_flags, "rows": rows, "table": table}, f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
