"""How much a policy's chunks disagree from one query to the next, on the demonstrations.

An executor that queries every S steps has, on the O overlapping steps, the previous chunk's
plan and the new chunk: ChunkFlow's blend mixes them, ``latest`` takes the new one, temporal
ensembling averages every chunk that covers a step, ``none`` (O = 0) never has two. What it
mixes matters: two chunks that err the same way agree, two that err differently do not. This
measures it where the answer is known: on pairs of demonstration windows S steps apart (clean
histories, the same windows for every run of a seed), each run's deterministic chunks at
both queries (the Gaussian head's mean; the flow head's ``--flow-deterministic`` chunk), in
normalised action units over the valid overlap entries:

* ``disagreement``: ``|c_new[j] - c_old[S + j]|``, j < O, what the two queries disagree on;
* ``error_old``, ``error_new``: each chunk's ``|c - y|`` on the overlap (y the demonstration);
* ``ratio``: disagreement / error_new. Two independent errors of equal size give about √2 (for
  Gaussian errors, exactly); errors shared by consecutive queries give less.

With ``--closed-loop N`` it also rolls each policy out on N held-out episodes, drawn as its
run's evaluation draws them (:func:`cfjax.evaluation.eval_keys`), under ChunkFlow's blend
(deterministic, the run's geometry) and gives ``closed_loop``: the same disagreement between
consecutive queries' raw chunks on the states the policy itself reaches, where no
demonstration says what is right.

With ``--executed-episodes N`` (default 64) it also runs each executor of :data:`EXECUTED`
open loop along N whole demonstrations: the policy is queried at every demonstration state
(clean history) its executor would query at, the executor turns those chunks into actions, and
``executed/NAME`` is their mean ``|a - y|`` against the demonstrator's actions over the valid
steps (normalised units). It separates what an executor does to the policy's accuracy from
what the closed loop adds.

  python -m experiments.replan_agreement "runs/x/gaussian/s{seed}" "runs/x/flow/s{seed}" \\
      --seeds 0,1,2,3,4

Prints a Markdown table (mean ± 95% CI over the seeds) and writes ``OUT.{json,md}``.
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys

from experiments import common

METRICS = ("disagreement", "error_old", "error_new", "ratio", "closed_loop")
EXECUTED = ("chunkflow", "temporal_ensemble", "latest", "none")


def executed_metric(name: str) -> str:
  """The result key of executor ``name``'s open-loop error: ``executed/NAME``."""
  return f"executed/{name}"


EXECUTED_METRICS = tuple(executed_metric(name) for name in EXECUTED)
STAGES = ("bc_final", "awac_final")


def build_parser() -> argparse.ArgumentParser:
  from cfjax import networks  # pylint: disable=import-outside-toplevel

  parser = argparse.ArgumentParser(
    prog="python -m experiments.replan_agreement", description=__doc__.split("\n")[0]
  )
  parser.add_argument("runs", nargs="+", help="run folders (of one seed, or {seed} templates)")
  parser.add_argument("--stage", default="bc_final", choices=STAGES)
  parser.add_argument("--windows", type=int, default=4096, help="demonstration window pairs")
  parser.add_argument("--seed", type=int, default=0, help="the windows' sampling key")
  parser.add_argument(
    "--closed-loop", type=int, default=0, help="also N rollouts under the blend (0: none)"
  )
  parser.add_argument(
    "--executed-episodes",
    type=int,
    default=64,
    help="demonstrations to run each executor open loop along (0: none)",
  )
  parser.add_argument(
    "--seeds", default="", help="comma-separated seeds filling each run's {seed} (see above)"
  )
  parser.add_argument(
    "--flow-deterministic",
    default=None,
    choices=networks.FLOW_DETERMINISTIC,
    help="the flow runs' deterministic chunk (cfjax.train's flag; default: each checkpoint's; "
    "Gaussian runs execute their mean either way)",
  )
  parser.add_argument("--out", default="runs/replan_agreement", help="OUT.json / OUT.md")
  return parser


def overlap_agreement(old, new, target_old, target_new, mask_old, mask_new, S: int) -> dict:
  """:data:`METRICS` of chunks ``old``, ``new`` ``[N, L, A]`` (numpy, normalised) of windows S
  steps apart, their demonstrations' ``target_*`` and valid steps ``mask_* [N, L]``: means over
  the overlap entries valid in both windows."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  L = old.shape[1]
  O = L - S
  valid = (mask_old[:, S:] > 0) & (mask_new[:, :O] > 0)  # [N, O]
  if O < 1 or not valid.any():
    raise ValueError(f"no overlap to compare: L = {L}, S = {S}, valid entries {int(valid.sum())}")
  plan, fresh, y = old[:, S:], new[:, :O], target_new[:, :O]

  def mean(x):
    return float(np.abs(x)[valid].mean())

  out = {
    "disagreement": mean(fresh - plan),
    "error_old": mean(plan - y),
    "error_new": mean(fresh - y),
  }
  out["ratio"] = out["disagreement"] / out["error_new"]
  return out


def chunk_disagreement(chunks, chunk_valid, S: int) -> float:
  """Mean ``|c_{k+1}[j] - c_k[S + j]|`` over j < O and the consecutive query pairs valid in
  both, of chunks ``[B, K, L, A]`` (numpy, normalised) queried every S steps."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  O = chunks.shape[2] - S
  both = (chunk_valid[:, 1:] > 0) & (chunk_valid[:, :-1] > 0)  # [B, K - 1]
  if O < 1 or not both.any():
    raise ValueError(f"no consecutive queries to compare: O = {O}, pairs {int(both.sum())}")
  diff = np.abs(chunks[:, 1:, :O] - chunks[:, :-1, S:])  # [B, K - 1, O, A]
  return float(diff[both].mean())


@functools.cache
def _window_chunks():
  """``bc.clean_window_chunks`` jitted (policy and window static), one wrapper for the module."""
  import jax  # pylint: disable=import-outside-toplevel

  from cfjax import bc as bc_lib  # pylint: disable=import-outside-toplevel

  return jax.jit(bc_lib.clean_window_chunks, static_argnums=(0, 3))


def executed_error(executed, actions, length) -> float:
  """Mean ``|executed - actions|`` over the valid steps ``t < length[i]`` of each episode;
  ``executed``, ``actions`` ``[N, T, A]`` (numpy), ``length [N]``."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  valid = np.arange(actions.shape[1])[None, :] < np.asarray(length)[:, None]  # [N, T]
  if not valid.any():
    raise ValueError("no valid demonstration steps to compare")
  return float(np.abs(executed - actions)[valid].mean())


def executed_errors(chunks, actions, length, executors: dict) -> dict:
  """``{executed_metric(NAME): error}``: each executor of ``executors`` fed the chunks ``[N, T, L,
  A]`` (the chunk queried at every step of N episodes) of its query times
  (:func:`cfjax.chunking.execute_chunks`), its ``[N, T, A]`` actions scored against
  ``actions`` by :func:`executed_error`."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  from cfjax import chunking  # pylint: disable=import-outside-toplevel

  steps = int(np.shape(chunks)[1])
  out = {}
  for name, executor in executors.items():
    run = jax.jit(jax.vmap(lambda c, ex=executor: chunking.execute_chunks(ex, c, steps)))
    executed = np.asarray(run(np.asarray(chunks)[:, :: executor.query_period]))
    out[executed_metric(name)] = executed_error(executed, actions, length)
  return out


def open_loop_errors(policy, params, demos, config, episodes: int) -> dict:
  """:func:`executed_errors` of each executor of :data:`EXECUTED` (the run's geometry, d = 0)
  along the first ``episodes`` demonstrations, with the policy's deterministic chunks at every
  demonstration state (clean history), in normalised units (every executor here averages
  chunk entries with weights summing to one, so it commutes with the normalisation)."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  from cfjax import data as data_lib  # pylint: disable=import-outside-toplevel
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel
  from cfjax import normalization  # pylint: disable=import-outside-toplevel

  demos = data_lib.select_episodes(demos, np.arange(min(episodes, demos.num_episodes))).as_jax()
  spec, p = config.spec, policy.config.p
  num, steps = demos.actions.shape[:2]
  grid = jnp.meshgrid(jnp.arange(num), jnp.arange(steps), indexing="ij")
  # slice_chunk_pair's window 0 starts S steps before its t: the windows starting at each t
  pair = jax.vmap(lambda e, t: data_lib.slice_chunk_pair(demos, e, t + spec.S, spec, p))
  batch = pair(grid[0].ravel(), grid[1].ravel())
  chunks = _window_chunks()(policy, params, batch, 0)
  actions = normalization.normalized_actions(policy.config, demos.actions)
  return executed_errors(
    np.asarray(chunks[0]).reshape(num, steps, spec.L, -1),
    np.asarray(actions),
    np.asarray(demos.length),
    executors_lib.build(config, EXECUTED, delay=0),
  )


def run_agreement(
  run_dir: pathlib.Path,
  stage: str,
  windows: int,
  key: int,
  closed_loop: int = 0,
  executed_episodes: int = 0,
  flow_deterministic: str | None = None,
) -> dict:
  """:func:`overlap_agreement` of ``run_dir``'s ``stage`` policy on ``windows`` pairs, with
  ``closed_loop`` > 0 the :func:`chunk_disagreement` of as many blend rollouts, and with
  ``executed_episodes`` > 0 its :func:`open_loop_errors`. ``flow_deterministic``: a flow
  policy's deterministic chunk (:func:`cfjax.finished_runs.with_flow_deterministic`; None:
  the checkpoint's)."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  from cfjax import data as data_lib  # pylint: disable=import-outside-toplevel
  from cfjax import finished_runs  # pylint: disable=import-outside-toplevel

  config, env, demos, policy, _, params = finished_runs.restore_finished(run_dir, stage)
  if flow_deterministic is not None and policy.config.head == "flow":
    policy = finished_runs.with_flow_deterministic(policy, flow_deterministic)
  spec = config.spec
  batch = data_lib.sample_chunk_pairs(
    jax.random.PRNGKey(key), demos.as_jax(), spec, policy.config.p, windows
  )
  (old, _, y_old), (new, _, y_new) = (_window_chunks()(policy, params, batch, k) for k in (0, 1))
  mask = np.asarray(batch.target_mask)
  arrays = [np.asarray(x) for x in (old, new, y_old, y_new)]
  out = overlap_agreement(*arrays, mask[:, 0], mask[:, 1], spec.S)
  out["closed_loop"] = float("nan")
  if closed_loop > 0:
    from cfjax import evaluation, executors as executors_lib  # pylint: disable=import-outside-toplevel
    from cfjax import normalization, plan as plan_lib, rollouts  # pylint: disable=import-outside-toplevel

    blend = executors_lib.build(config, ["chunkflow"])["chunkflow"]
    resets, key = evaluation.eval_keys(plan_lib.eval_seed(config.seed), closed_loop)
    traj = rollouts.rollout(
      env, policy, params, key, executor=blend, reset_keys=resets, deterministic=True
    )
    plans = np.asarray(normalization.normalized_actions(policy.config, traj.chunks))
    out["closed_loop"] = chunk_disagreement(plans, np.asarray(traj.chunk_valid), traj.query_period)
  if executed_episodes > 0:
    out.update(open_loop_errors(policy, params, demos, config, executed_episodes))
  return out


def markdown(table: dict, runs: list[str], metrics=METRICS) -> str:
  """``{run: {metric: summary}}`` as Markdown (mean ± 95% CI; the mean alone for one seed),
  a column per metric of ``metrics``."""
  lines = ["| run | " + " | ".join(metrics) + " |", "|---|" + "---:|" * len(metrics)]
  for run in runs:
    lines.append(
      f"| {run} | " + " | ".join(common.format_ci(table[run][m], 4) for m in metrics) + " |"
    )
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  if args.windows < 1 or args.closed_loop < 0 or args.executed_episodes < 0:
    parser.error(
      "--windows must be >= 1, --closed-loop and --executed-episodes >= 0, got "
      f"{args.windows}, {args.closed_loop}, {args.executed_episodes}"
    )
  try:
    seeds = common.template_seeds(args.seeds, args.runs)
  except ValueError as e:
    parser.error(str(e))
  per_seed = {
    run: {
      str(s): run_agreement(
        pathlib.Path(run if s is None else run.format(seed=s)),
        args.stage,
        args.windows,
        args.seed,
        args.closed_loop,
        args.executed_episodes,
        args.flow_deterministic,
      )
      for s in seeds
    }
    for run in args.runs
  }
  executed = list(EXECUTED_METRICS) if args.executed_episodes else []
  table = {
    run: {m: common.summary([v[m] for v in by_seed.values()]) for m in (*METRICS, *executed)}
    for run, by_seed in per_seed.items()
  }
  body = [
    markdown(table, list(args.runs)),
    "",
    f"{args.windows} pairs of demonstration windows S steps apart (clean histories), each "
    f"run's {args.stage} deterministic chunks at both queries; normalised action units, means "
    "over the overlap entries valid in both windows"
    + (
      f"; closed_loop: the same between consecutive queries of {args.closed_loop} rollouts "
      "under the blend (held-out resets)"
      if args.closed_loop
      else ""
    )
    + (f"; mean ± 95% CI over seeds {seeds}." if args.seeds else " (one seed)."),
  ]
  if executed:
    body += [
      "",
      markdown(table, list(args.runs), executed),
      "",
      f"Each executor open loop along {args.executed_episodes} whole demonstrations (queried "
      "at the demonstration's states, clean histories): mean |a - y| of its executed actions "
      "against the demonstrator's, normalised units, over the valid steps.",
    ]
  common.publish(
    args.out,
    "experiments.replan_agreement",
    argv,
    "Query-to-query agreement of the chunks on the overlap",
    body,
    {"table": table, "per_seed": per_seed, "args": vars(args)},
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
