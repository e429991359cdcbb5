"""The first AWAC updates of a run, at full precision: to tell whether two commits (or two XLA
configurations) run the same AWAC program.

From a finished run's ``bc_final`` this builds the run's AWAC state exactly as
``cfjax.pipeline.run_awac`` does, collects the first iteration's rollout and applies N updates
for each N of ``--updates`` (each from the same start), printing a checksum of the rollout's
actions and each N's averaged metrics with every digit. Run it from a checkout of each commit
(``PYTHONPATH=<checkout> python -m experiments.awac_first_updates RUN``); equal output means
the AWAC program of the two agrees to the last bit over those updates.

  python -m experiments.awac_first_updates runs/paper-factorial/base/s0 --updates 1,10,100
"""

from __future__ import annotations

import argparse
import json
import sys

from experiments import common

KEYS = ("awac/loss", "critic/q_loss", "awac/kl", "awac/adv_mean")


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.awac_first_updates", description=__doc__.split("\n")[0]
  )
  parser.add_argument("run", help="a finished cfjax.train run folder (its bc_final)")
  parser.add_argument("--updates", default="1,10,100", help="comma-separated update counts")
  return parser


def first_updates(run_dir: str, counts: tuple[int, ...]) -> dict:
  """``{"actions_sum", "updates<N>": {metric: value}}`` of the run's first AWAC iteration."""
  import dataclasses  # pylint: disable=import-outside-toplevel

  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  from cfjax import awac as awac_lib  # pylint: disable=import-outside-toplevel
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import finished_runs, pipeline  # pylint: disable=import-outside-toplevel
  from cfjax.data import replay as replay_lib  # pylint: disable=import-outside-toplevel

  config, env, demos, policy, critics, params = finished_runs.restore_finished(run_dir, "bc_final")
  plan = config_lib.plan(config).awac
  state = awac_lib.init_awac_state(critics, params, plan.init_key(), plan.config)
  traj = pipeline._awac_collect(plan, env, policy)(state.params, plan.collect_key(1), plan.num_envs)
  episodes = replay_lib.episodes_from_trajectory(traj)
  replay = replay_lib.add_episodes(replay_lib.init_replay(plan.replay_episodes, episodes), episodes)
  demo_eps = replay_lib.episodes_from_demos(demos)
  out: dict = {"actions_sum": float(np.asarray(traj.actions, np.float64).sum())}
  for n in counts:
    update = awac_lib.make_awac_update(
      policy, critics, plan.spec, dataclasses.replace(plan.config, updates_per_call=n)
    )
    start = jax.tree_util.tree_map(lambda x: x.copy(), state)  # the update donates its state
    _, metrics = update(start, demo_eps, replay, plan.update_key(1))
    out[f"updates{n}"] = {k: float(metrics[k]) for k in KEYS}
  return out


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  try:
    counts = common.parse_ints(args.updates)
  except ValueError as e:
    parser.error(f"--updates: {e}")
  try:
    common.run_config(args.run)
  except (ValueError, OSError) as e:
    parser.error(f"{args.run}: {e}")
  print(json.dumps(first_updates(args.run, counts), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
