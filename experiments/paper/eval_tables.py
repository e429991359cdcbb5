"""The evaluation tables: ``main``, ``stabilizers``, ``jitter`` and ``filters`` evaluate the
base runs' final checkpoints under other executors (no retraining); ``latency`` evaluates the
base runs and a flow-head run per seed under every executor and inference delay."""

from __future__ import annotations

import pathlib

import numpy as np

from experiments import common
from experiments.paper.base import (
  Ctx,
  _cached_eval,
  _write,
  aggregate,
  effects_markdown,
  evaluate_executors,
  markdown_table,
  paired_effects,
  train_runs,
)


# ----------------------------------------------------------------------------------------------
# The evaluation-only tables.


def table_main(ctx: Ctx) -> pathlib.Path:
  """tab:main_results: the executors on one trained policy per seed."""
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  train_runs(ctx, "base", {"base": []})
  per_seed = {
    seed: evaluate_executors(
      ctx, seed, lambda c: executors_lib.build(c, executors_lib.names(main_table=True))
    )
    for seed in ctx.seeds
  }
  table = aggregate(per_seed)
  body = [
    "Executors on each seed's final (AWAC) policy, the same held-out resets for every row. "
    "`savgol`, `butterworth` and `spline` run the `latest` stream through a causal filter "
    "online (closed loop); `none` executes raw chunks back to back (O = 0).",
    "",
    markdown_table(table, first="executor"),
  ]
  return _write(ctx, "main", "Main results (tab:main_results)", body, {"rows": table})


def _stabilizer_executors(config) -> dict:
  from cfjax import chunking  # pylint: disable=import-outside-toplevel

  L, O = config.chunk_len, config.overlap
  spec = chunking.ChunkSpec(L, O, 0)
  out = {"A1: O=0 (none)": chunking.make_executor("none", chunking.ChunkSpec(L, 0, 0))}
  for o in (2, 4, 8):
    if o < L and o <= L - 1:
      out[f"A1: naive overlap O={o} (latest)"] = chunking.make_executor(
        "latest", chunking.ChunkSpec(L, o, 0)
      )
  out["A2: no smoothing (latest, run's O)"] = chunking.make_executor("latest", spec)
  out["A2: + blend (O=2)"] = chunking.make_executor(
    "blend", chunking.ChunkSpec(L, min(2, L - 1), 0), blend_against=config.blend_against
  )
  for alpha in (0.1, 0.3):
    out[f"A2: + EMA (α={alpha})"] = chunking.make_executor("ema", spec, alpha=alpha)
  out["A2: blend (run's O) + EMA (α=0.3)"] = chunking.make_executor(
    "blend_ema", spec, alpha=0.3, blend_against=config.blend_against
  )
  out["chunkflow (blend, run's O)"] = chunking.make_executor(
    "blend", spec, blend_against=config.blend_against
  )
  return out


def table_stabilizers(ctx: Ctx) -> pathlib.Path:
  """tab:abl_infer_stab A1/A2: inference-time stabilisers, no retraining."""
  train_runs(ctx, "base", {"base": []})
  per_seed = {s: evaluate_executors(ctx, s, _stabilizer_executors) for s in ctx.seeds}
  table = aggregate(per_seed)
  body = [
    "A1: the trained policy executed with a naive overlap (the newest chunk wins) at O = 0, 2, "
    "4, 8. A2: lightweight smoothing on top. **Warm start** (re-using the previous chunk's "
    "latent as the next query's initialisation) is not defined for cfjax's policy head: a "
    "Gaussian MLP/transformer head maps (observation, history) to the chunk in one pass and "
    "has no latent or iterative decoder to warm-start, so that row is absent.",
    "",
    markdown_table(table, first="executor"),
  ]
  return _write(
    ctx,
    "stabilizers",
    "Inference-time stabilisers (tab:abl_infer_stab A1/A2)",
    body,
    {"rows": table},
  )


def table_jitter(ctx: Ctx) -> pathlib.Path:
  """tab:abl_infer_stab B: control-delay jitter ±j ms and inference delay d, chunkflow."""
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  train_runs(ctx, "base", {"base": []})
  per_seed: dict[int, dict] = {}
  for seed in ctx.seeds:
    rows = {}
    for j in (0, 10, 50, 100):
      got = evaluate_executors(
        ctx,
        seed,
        lambda c: executors_lib.build(c, ["chunkflow"], delay=c.delay),
        jitter=float(j) or None,
      )
      rows[f"jitter ±{j} ms"] = got["chunkflow"]
    for d in (0, 1, 2):
      got = evaluate_executors(
        ctx, seed, lambda c, d=d: executors_lib.build(c, ["chunkflow"], delay=d)
      )
      rows[f"inference delay d={d}"] = got["chunkflow"]
    per_seed[seed] = rows
  table = aggregate(per_seed)
  body = [
    "ChunkFlow's executor on each seed's final policy. Jitter: each control step's action "
    "is applied late by a delay drawn uniformly in ±j ms (the previous action holds meanwhile; "
    "cfjax.rollouts). Inference delay d: the chunk queried at t_k arrives at t_k + d and its "
    "first d steps are frozen (the policy was trained with the run's d).",
    "",
    markdown_table(table, first="condition"),
  ]
  return _write(ctx, "jitter", "Delay robustness (tab:abl_infer_stab B)", body, {"rows": table})


OFFLINE_FILTERS = {
  "savgol": {},
  "butterworth": {},
  "smoothing_spline": {"lam": 0.01},
}


def _offline_rows(ctx: Ctx, seed: int) -> dict:
  """The recorded ``latest`` stream re-filtered offline (non-causal) and scored."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import evaluation, filters, metrics, pipeline  # pylint: disable=import-outside-toplevel
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  def compute():
    config, env, _, policy, _, params = ctx.restore(ctx.base_dir(seed))
    ex = executors_lib.build(config, ["latest"])
    plan = config_lib.plan(config).eval
    plan = plan.replace(executors=ex, num_envs=ctx.args.eval_envs or config.eval_envs)
    result = pipeline.evaluate_run(plan, env, policy, params, return_trajectories=True)
    traj = result.trajectories["latest"]
    spec = evaluation.metrics_spec(ex["latest"])
    hz = float(env.control_hz)
    rows = {}
    for name, params_ in OFFLINE_FILTERS.items():
      smoothed = filters.apply_filter(name, traj.actions, traj.valid, hz, **params_)
      scored = metrics.compute(
        np.asarray(smoothed, np.float32),
        traj.chunks,
        spec,
        mask=traj.valid,
        chunk_mask=traj.chunk_valid,
        control_hz=hz,
      )
      rows[f"offline {name} (latest)"] = {
        k: float(v) for k, v in scored.items() if np.isscalar(v) or np.ndim(v) == 0
      }
    return rows

  return _cached_eval(ctx.base_dir(seed), "filters-offline", compute)


def _filter_executors(config) -> dict:
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  return executors_lib.build(config, ["latest", "savgol", "butterworth", "spline", "chunkflow"])


def table_filters(ctx: Ctx) -> pathlib.Path:
  """tab:ablation_filter_main: causal filters in closed loop against the blend, and the same
  filters offline on a recorded stream (labelled)."""

  train_runs(ctx, "base", {"base": []})
  per_seed = {}
  for seed in ctx.seeds:
    closed = evaluate_executors(ctx, seed, _filter_executors)
    rows = {
      "no smoothing (latest)": closed["latest"],
      "Savitzky–Golay, causal, closed loop": closed["savgol"],
      "Butterworth 2.5 Hz, causal, closed loop": closed["butterworth"],
      "smoothing spline, causal, closed loop": closed["spline"],
      "chunkflow (blend)": closed["chunkflow"],
    }
    rows.update(_offline_rows(ctx, seed))
    per_seed[seed] = rows
  table = aggregate(per_seed)
  body = [
    "Closed loop: the filter runs inside the rollout on the `latest` stream (what the robot "
    "executes is the filtered action; cfjax.filters.causal_filter: Savitzky–Golay 5/2 at the "
    "newest sample, Butterworth order 2 at 2.5 Hz, a cubic smoothing spline over the last 8 "
    "actions). **Offline** rows re-filter the recorded `latest` stream afterwards with the "
    "zero-phase (non-causal) filters of cfjax.filters; the episode is not re-simulated, so "
    "their Success is the unfiltered stream's and only the smoothness columns change.",
    "",
    markdown_table(table, first="method"),
  ]
  return _write(
    ctx,
    "filters",
    "Post-hoc filters against the blend (tab:ablation_filter_main)",
    body,
    {"rows": table},
  )


# ----------------------------------------------------------------------------------------------
# Latency: every executor x inference delay x both heads.

LATENCY_DELAYS = (0, 1, 2, 3, 4)
# The trained policies, by row label: the base run (Gaussian), a flow run, and a flow run
# trained with training-time RTC's clean prefix over every delay of the table.
LATENCY_HEADS = {
  "gaussian": {},
  "flow": {"policy_head": "flow"},
  "flow_rtc_train": {"policy_head": "flow", "rtc_train_delay": max(LATENCY_DELAYS)},
}
# `none` (O = 0) has no overlap to freeze, so cfjax runs it at d = 0 whatever the delay: left out.
LATENCY_EXECUTORS = ("chunkflow", "temporal_ensemble", "latest", "bid", "bid_contrast", "rtc")
# A policy trained with --rtc-train-delay: its own executor beside the blend of the same policy.
RTC_TRAIN_EXECUTORS = ("chunkflow", "rtc_train")
KEEP_FRACTION = 0.9  # an executor "keeps" its d = 0 success at d while success(d) >= 0.9 x it
# (metric, +1 higher is better / -1 lower) of the paired latency comparisons.
LATENCY_METRICS = (("success", +1), ("msd2", -1), ("bjump", -1))


def latency_executors(label: str) -> tuple[str, ...]:
  """The executors the latency table runs on the policy of row label ``label``
  (:data:`LATENCY_HEADS`): :data:`RTC_TRAIN_EXECUTORS` on an RTC-trained one, else those of
  :data:`LATENCY_EXECUTORS` that run on its head."""
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  overrides = LATENCY_HEADS[label]
  if overrides.get("rtc_train_delay"):
    return RTC_TRAIN_EXECUTORS
  head = overrides.get("policy_head", "gaussian")
  return tuple(n for n in LATENCY_EXECUTORS if head in executors_lib.REGISTRY[n].heads)


def largest_kept_delay(success_by_delay: dict[int, float], keep: float = KEEP_FRACTION) -> int:
  """The largest d such that every delay from 0 to d keeps ``success(d) >= keep · success(0)``
  (``success_by_delay``: ``{d: success}`` with d = 0 present)."""
  base = success_by_delay[0]
  kept = 0
  for d in sorted(success_by_delay):
    if success_by_delay[d] < keep * base:
      break
    kept = d
  return kept


def latency_pairs(table: dict) -> tuple[dict, dict]:
  """The paired comparisons of the latency table's rows (``"<head> · <executor> · d=<d>"``):
  ``(against d = 0, against chunkflow)``, each ``{label: (row, reference row)}``: every cell
  at d > 0 against its executor's d = 0 row, and every executor other than chunkflow against
  its head's chunkflow row at the same d."""
  cells = [tuple(row.split(" · ")) for row in table]
  by_delay, against_blend = {}, {}
  for head, name, delay in cells:
    row = f"{head} · {name} · {delay}"
    base = f"{head} · {name} · d=0"
    if delay != "d=0" and base in table:
      by_delay[f"{head} · {name} · {delay}"] = (row, base)
    blend = f"{head} · chunkflow · {delay}"
    if name != "chunkflow" and blend in table:
      against_blend[f"{head} · {name} − chunkflow · {delay}"] = (row, blend)
  return by_delay, against_blend


def _valid_delays(config) -> list[int]:
  from cfjax import chunking  # pylint: disable=import-outside-toplevel

  out = []
  for d in LATENCY_DELAYS:
    try:
      chunking.ChunkSpec(config.chunk_len, config.overlap, d)
    except ValueError:
      continue
    out.append(d)
  return out


def table_latency(ctx: Ctx) -> pathlib.Path:
  """Every executor x inference delay d x both heads (issue 27): success and smoothness per
  cell, ARL per executor, and each executor's largest d keeping 90% of its d = 0 success."""
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  runs = train_runs(ctx, "latency", LATENCY_HEADS)
  per_seed: dict[int, dict] = {}
  kept: dict[int, dict] = {}
  for seed in ctx.seeds:
    rows, kept[seed] = {}, {}
    for head, by_seed in runs.items():
      names = latency_executors(head)
      config = common.run_config(by_seed[seed])
      success = {name: {} for name in names}
      for d in _valid_delays(config):
        got = evaluate_executors(
          ctx,
          seed,
          lambda c, d=d, names=names: executors_lib.build(c, names, delay=d),
          run_dir=by_seed[seed],
        )
        for name in names:
          rows[f"{head} · {name} · d={d}"] = got[name]
          success[name][d] = got[name]["success"]
      for name in names:
        kept[seed][f"{head} · {name}"] = {"kept_delay": float(largest_kept_delay(success[name]))}
    per_seed[seed] = rows
  table = aggregate(per_seed)
  kept_table = aggregate(kept)
  delay_pairs, blend_pairs = latency_pairs(table)
  by_delay = paired_effects(table, delay_pairs, LATENCY_METRICS)
  against_blend = paired_effects(table, blend_pairs, LATENCY_METRICS)
  body = [
    "Each seed's final policy of each head (the base run: Gaussian; `DIR/latency/flow`: "
    "`--policy-head=flow`; `DIR/latency/flow_rtc_train`: the flow head trained with "
    f"`--rtc-train-delay={LATENCY_HEADS['flow_rtc_train']['rtc_train_delay']}`, under its "
    "`rtc_train` executor and the blend) under every executor at inference delay d: the chunk "
    "queried at "
    "t_k is computed from the observation at t_k and arrives at t_k + d, its first d steps "
    "frozen to the plan (cfjax.chunking). The policies were trained at the run's own d. "
    "`none` (O = 0) has no overlap to freeze and is left out. ARL: the policy's latency per "
    "executed action at batch 1 (the whole draw: N samples for `bid`, K guided steps for "
    "`rtc`).",
    "",
    markdown_table(table, first="head · executor · delay"),
    "",
    f"Largest d at which each executor keeps >= {KEEP_FRACTION:.0%} of its d = 0 success (every "
    "delay up to it does; per seed, then mean ± 95% CI over seeds):",
    "",
    markdown_table(kept_table, columns=("kept_delay",), first="head · executor"),
    "",
    "Each cell at d against the same executor at d = 0, paired over seeds:",
    "",
    effects_markdown(by_delay, "head · executor · d − d=0", LATENCY_METRICS),
    "",
    "Each executor against the blend (chunkflow) of its head at the same d, paired over seeds:",
    "",
    effects_markdown(against_blend, "head · executor − chunkflow · d", LATENCY_METRICS),
  ]
  return _write(
    ctx,
    "latency",
    "Executors under inference delay, both heads (issue 27)",
    body,
    {
      "rows": table,
      "kept_delay": kept_table,
      "against_d0": by_delay,
      "against_chunkflow": against_blend,
      "runs": {h: {str(s): str(p) for s, p in r.items()} for h, r in runs.items()},
    },
  )
