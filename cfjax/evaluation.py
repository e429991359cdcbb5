"""Side-by-side evaluation of executors on the same params and episodes (docs/design.md §4).

``evaluate`` runs the jitted rollout (:mod:`cfjax.rollouts`) once per executor from the SAME
reset keys (held-out episodes derived from ``seed``), then computes success and every metric of
:func:`cfjax.metrics.compute` on the executed actions and raw chunks, with the validity masks
of the trajectory. Returns an :class:`EvalResult` with ``.table`` (name -> metrics),
``.spread`` (name -> standard error per metric over episodes), ``.markdown`` and, if asked,
the trajectories.

Held-out keys: episode ``i`` is reset from ``split(fold_in(PRNGKey(seed), EVAL_STREAM),
num_envs)[i]``; sampling and jitter use ``fold_in(PRNGKey(seed), EVAL_STREAM + 1)``.
``EVAL_STREAM`` is a fixed constant so that a trainer that draws its own keys from
``PRNGKey(seed)`` directly does not replay the evaluation episodes.

Temporal ensembling queries every step: its chunks are handed to the metrics with the spec
of stride 1 (``ChunkSpec(L, L - 1)``), as :func:`cfjax.metrics.compute` asks, so its Bjump
compares chunks queried one step apart over ``L - 1`` positions.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import jax
import numpy as np

from cfjax import chunking
from cfjax import distributed
from cfjax import heads
from cfjax import metrics as metrics_lib
from cfjax import rollouts
from cfjax import tables
from cfjax import timing
from cfjax import env_steps

EVAL_STREAM = 0x5EED_E7A1 & 0x7FFFFFFF


@dataclasses.dataclass(frozen=True)
class EvalResult:
  """Evaluation of one or several executors on the same params and episodes.

  Attributes:
    table: ``{executor name: {"success": float, <metrics.METRIC_KEYS>: float,
      "num_episodes": int, "mean_return": float, "final/<key>": float, ["arl": seconds],
      ["avg_len", "len>=1" .. "len>=N": for an env with ``num_subtasks``]}}``;
      ``final/<key>`` is the episode mean of the env's ``State.metrics[key]`` at the last
      valid step; ``prediction_age`` the executor's :func:`mean_prediction_age` (control
      steps between a prediction's observation and its execution, a property of the
      executor alone).
    spread: ``{executor name: {key: standard error over episodes}}`` for the same keys.
    ci95: ``{executor name: {key: half-width of the 95% CI of the mean}}`` (Student t over
      the episodes where the value is defined; :func:`cfjax.metrics.ci95_halfwidth`).
    counts: ``{executor name: {key: episodes where the value is defined}}`` (n of each mean).
    markdown: the table via :func:`cfjax.tables.to_markdown` (``final/*`` and
      ``mean_return`` left out; mean ± 95% CI).
    trajectories: ``{executor name: Trajectory}`` when asked, else None.
    config: JSON-friendly description of the run (seed, num_envs, horizon, executors, ...).
  """

  table: dict[str, dict[str, float]]
  spread: dict[str, dict[str, float]]
  ci95: dict[str, dict[str, float]]
  counts: dict[str, dict[str, int]]
  markdown: str
  trajectories: dict[str, rollouts.Trajectory] | None
  config: dict[str, Any]


def metrics_spec(executor: chunking.Executor) -> chunking.ChunkSpec:
  """The spec whose stride is the executor's query period (``cfjax.metrics.metric_spec``)."""
  return metrics_lib.metric_spec(executor.spec, executor.query_period)


def eval_keys(seed: int, num_envs: int) -> tuple[jax.Array, jax.Array]:
  """``(reset_keys [num_envs, 2], key)`` of the held-out evaluation episodes for ``seed``."""
  base = jax.random.PRNGKey(seed)
  reset_keys = jax.random.split(jax.random.fold_in(base, EVAL_STREAM), num_envs)
  return reset_keys, jax.random.fold_in(base, EVAL_STREAM + 1)


def mean_prediction_age(executor: chunking.Executor, horizon: int) -> float:
  """Mean age (control steps) of the predictions the executed actions are made of, over the
  steady state ``t >= L`` of a ``horizon``-step episode (:func:`cfjax.chunking.prediction_ages`;
  all steps when ``horizon <= L``)."""
  ages = chunking.prediction_ages(executor, horizon)
  start = executor.spec.L if horizon > executor.spec.L else 0
  return float(ages[start:].mean())


def _named_executors(executors) -> dict[str, chunking.Executor]:
  if isinstance(executors, chunking.Executor):
    executors = [executors]
  if isinstance(executors, Mapping):
    named = dict(executors)
  elif isinstance(executors, Sequence) and not isinstance(executors, str):
    named = {}
    for ex in executors:
      name = getattr(ex, "name", None)
      if name in named:
        name = f"{name}#{sum(1 for n in named if n.split('#')[0] == ex.name)}"
      named[name] = ex
  else:
    raise ValueError(
      f"executors must be an Executor, a list of them or a dict name -> "
      f"Executor, got {type(executors).__name__}"
    )
  if not named:
    raise ValueError("executors must name at least one executor")
  for name, ex in named.items():
    if not isinstance(ex, chunking.Executor):
      raise ValueError(
        f"executor {name!r} must come from cfjax.chunking.make_executor, got {type(ex).__name__}"
      )
  return named


def _policy_call_times(policy, params, env, history_len, reset_keys, n, executor=None):
  """Wall seconds ``[n]`` of the jitted policy call at batch 1 (timing.arl input), on the
  first episode's initial observation. ``reset_keys`` ``[B, 2]``: the evaluation's own, so the
  reset is the rollouts' compiled one (:func:`cfjax.env_steps.batched_env`). With a proposal
  ``executor`` (RTC, BID) the call is its whole draw (:func:`cfjax.heads.draw_for`)."""
  state = env_steps.batched_env(env).reset(reset_keys)
  obs, instruction = state.obs[:1], state.info["instruction"][:1]
  history = jax.numpy.zeros((1, history_len, env.action_size), obs.dtype)
  mask = jax.numpy.ones((1, history_len), obs.dtype)
  key = jax.random.PRNGKey(0)
  args = (params, obs, history, mask, instruction, key)
  if executor is None or executor.proposal is None:
    fn = jax.jit(lambda *a: heads.draw(policy, *a, 0.0))  # the deterministic chunk, any head
  else:
    exec_state = jax.tree_util.tree_map(lambda x: x[None], executor.init(env.action_size))
    fn = jax.jit(
      lambda p, o, h, m, i, k: heads.draw_for(executor, policy, p, o, h, m, i, exec_state, k, 0.0)
    )
  return timing.time_policy_calls(fn, args, n=n, warmup=2)


def check_params(policy, params) -> None:
  """Refuses ``params`` that are not the policy's: None, or a tree of other structure or leaf
  shapes than ``policy.init`` makes (params of another network, e.g. other hidden sizes),
  naming the first difference. A policy without ``init`` is taken at its word."""
  if params is None:
    raise ValueError(
      "params is None: pass the policy's parameters (policy.init(key), or a finished run's: "
      "cfjax.finished_runs.restore_finished)"
    )
  init = getattr(policy, "init", None)
  if init is None:
    return
  paths = jax.tree_util.tree_flatten_with_path
  want = {
    jax.tree_util.keystr(k): v.shape
    for k, v in paths(jax.eval_shape(init, jax.random.PRNGKey(0)))[0]
  }
  got = {jax.tree_util.keystr(k): tuple(np.shape(v)) for k, v in paths(params)[0]}
  if set(got) != set(want):
    raise ValueError(
      "params do not fit the policy (another network?): missing "
      f"{sorted(set(want) - set(got))[:3]}, unexpected {sorted(set(got) - set(want))[:3]}"
    )
  for name, shape in want.items():
    if got[name] != tuple(shape):
      raise ValueError(
        f"params do not fit the policy (another network?): {name} has shape {got[name]}, "
        f"the policy's is {tuple(shape)}"
      )


def evaluate(
  env,
  policy,
  params,
  *,
  executors,
  num_envs: int,
  seed: int,
  horizon: int | None = None,
  deterministic: bool = True,
  jitter: float | None = None,
  control_hz: float | None = None,
  hf_cutoff: float = 0.5,
  return_trajectories: bool = False,
  record_obs: bool = False,
  record_qpos: bool = False,
  measure_arl: bool = False,
  arl_calls: int = 20,
  loop: str = "flat",
  mesh=None,
  weak_params=None,
) -> EvalResult:
  """Evaluates one or several executors side by side on the same params and episodes.

  Args:
    env: unbatched env (see :func:`cfjax.rollouts.make_rollout`).
    policy: policy object with ``apply`` (``cfjax.networks.Policy``).
    params: policy parameters.
    executors: an Executor, a list (named by ``ex.name``; repeats get ``#1``, ``#2``) or a
      dict name -> Executor.
    num_envs: episodes per executor.
    seed: evaluation seed (module docstring: held-out key derivation).
    horizon: control steps; default ``env.horizon``.
    deterministic: execute chunk means (default) or samples.
    jitter: control-delay jitter in ms (``cfjax.rollouts``), or None.
    control_hz: for the HF ratio; default ``env.control_hz`` (10 if the env has none).
    hf_cutoff: HF cutoff as a fraction of Nyquist.
    return_trajectories: keep the trajectories in the result.
    record_obs: record observations in the kept trajectories.
    record_qpos: record the MJX ``qpos`` in the kept trajectories (videos).
    measure_arl: also time the jitted policy call at batch 1 (deployment latency) and add
      ``arl`` (seconds per executed action, :func:`cfjax.timing.arl`) to each row.
    arl_calls: timed policy calls for the ARL.
    loop: rollout loop structure (``cfjax.rollouts.LOOPS``).
    mesh: a ``cfjax.distributed`` data mesh: the episodes are split over its devices
      (``num_envs`` must divide by its size) and the params replicated; same results.
    weak_params: a weaker policy's params of the same network, for the executors that
      contrast against one (:attr:`cfjax.chunking.Executor.contrasts`: BID's forward
      contrast; the run's BC checkpoint for its AWAC policy); required by those only.

  Returns:
    :class:`EvalResult`.
  """
  named = _named_executors(executors)
  check_params(policy, params)
  contrasting = [name for name, ex in named.items() if ex.contrasts]
  if contrasting and weak_params is None:
    raise ValueError(
      f"executors {contrasting} contrast against a weaker policy (BID's forward contrast): "
      "pass weak_params (e.g. the run's BC checkpoint, cfjax.finished_runs.restore_finished(run, "
      "stage='bc_final'))"
    )
  if contrasting:
    check_params(policy, weak_params)
  else:
    weak_params = None
  if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
    raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
    raise ValueError(f"seed must be an int, got {seed!r}")
  if horizon is None:
    horizon = getattr(env, "horizon", None)
    if horizon is None:
      raise ValueError("horizon is required when the env has no .horizon")
  if control_hz is None:
    control_hz = float(getattr(env, "control_hz", None) or 10.0)
  reset_keys, key = eval_keys(int(seed), int(num_envs))
  call_times = None
  if measure_arl:  # batch-1 latency: one device, as deployed
    p = rollouts.policy_history_len(policy)
    local = params if mesh is None else jax.device_get(params)
    local_weak = weak_params if mesh is None else jax.device_get(weak_params)
    call_times = _policy_call_times(policy, local, env, p, reset_keys, arl_calls)
  if mesh is not None:
    reset_keys = distributed.shard_batch(reset_keys, mesh)
    params, weak_params, key = distributed.replicate((params, weak_params, key), mesh)

  def params_for(ex, strong, weak):
    return heads.ContrastParams(strong, weak) if ex.contrasts else strong

  table, spread, ci95, counts, trajectories = {}, {}, {}, {}, {}
  for name, ex in named.items():
    traj = rollouts.rollout(
      env,
      policy,
      params_for(ex, params, weak_params),
      key,
      executor=ex,
      horizon=horizon,
      deterministic=deterministic,
      record_obs=record_obs and return_trajectories,
      record_qpos=record_qpos and return_trajectories,
      jitter=jitter,
      loop=loop,
      reset_keys=reset_keys,
    )
    times = call_times
    if call_times is not None and ex.proposal is not None:  # its draw is not the plain one
      local_ex = params_for(ex, local, local_weak)
      times = _policy_call_times(policy, local_ex, env, p, reset_keys, arl_calls, ex)
    table[name], spread[name], ci95[name], counts[name] = _executor_summary(
      traj, ex, int(horizon), control_hz, hf_cutoff, times, getattr(env, "num_subtasks", None)
    )
    if return_trajectories:
      trajectories[name] = traj

  config = {
    "seed": int(seed),
    "num_envs": int(num_envs),
    "horizon": int(horizon),
    "deterministic": bool(deterministic),
    "jitter_ms": jitter,
    "control_hz": control_hz,
    "hf_cutoff": hf_cutoff,
    "eval_stream": EVAL_STREAM,
    "metrics_version": metrics_lib.METRICS_VERSION,
    "executors": {name: ex.config() for name, ex in named.items()},
  }
  return EvalResult(
    table=table,
    spread=spread,
    ci95=ci95,
    counts=counts,
    markdown=_markdown(table, ci95),
    trajectories=trajectories if return_trajectories else None,
    config=config,
  )


def select(result: EvalResult, names: Sequence[str]) -> EvalResult:
  """The rows of ``result`` for the executors ``names`` (in that order), as if evaluated alone:
  every executor of :func:`evaluate` runs on the same episodes and keys, so a row does not
  depend on the others. Raises ``KeyError`` naming a name ``result`` lacks."""
  missing = [n for n in names if n not in result.table]
  if missing:
    raise KeyError(f"executors {missing} not in the evaluation (it has {list(result.table)})")
  table = {n: result.table[n] for n in names}
  ci95 = {n: result.ci95[n] for n in names}
  trajectories = result.trajectories
  return EvalResult(
    table=table,
    spread={n: result.spread[n] for n in names},
    ci95=ci95,
    counts={n: result.counts[n] for n in names},
    markdown=_markdown(table, ci95),
    trajectories=None if trajectories is None else {n: trajectories[n] for n in names},
    config={**result.config, "executors": {n: result.config["executors"][n] for n in names}},
  )


def _per_episode_values(
  traj: rollouts.Trajectory, metric_args, num_subtasks: int | None = None
) -> tuple[dict, dict]:
  """``(means, per_episode)``: the batch means of the metrics, and the per-episode values of
  the metrics, success, return, the env's final ``[B]`` metrics (``final/<key>``) and, for a
  chained env (``num_subtasks`` and a ``completed`` metric), Avg. Len and the rates of
  completing at least k subtasks (:func:`cfjax.metrics.chain_lengths`)."""
  executed, chunks, spec, mask, chunk_mask, control_hz, hf_cutoff = metric_args
  if mask is not None:
    metrics_lib.check_prefix_mask(mask)  # the jitted metrics do not check it
  static = {"control_hz": control_hz, "hf_cutoff": hf_cutoff}
  arrays = (executed, chunks, mask, chunk_mask)
  means = jax.device_get(metrics_lib.make_compute(spec, **static)(*arrays))
  per_episode = jax.device_get(metrics_lib.make_compute(spec, per_episode=True, **static)(*arrays))
  per_episode.pop("num_valid_steps", None)
  per_episode["success"] = np.asarray(traj.success)
  per_episode["mean_return"] = np.asarray(traj.rewards.sum(axis=1))
  for k, v in traj.final_metrics.items():
    v = np.asarray(v)
    if v.ndim == 1:
      per_episode[f"final/{k}"] = v
  if num_subtasks is not None and "completed" in traj.final_metrics:
    per_episode.update(metrics_lib.chain_lengths(traj.final_metrics["completed"], num_subtasks))
  return means, per_episode


def _executor_summary(
  traj, ex, horizon: int, control_hz: float, hf_cutoff: float, call_times, num_subtasks=None
):
  """One executor's ``(table row, spread, ci95, counts)`` (:class:`EvalResult`'s entries)."""
  spec = metrics_spec(ex)
  means, per_episode = _per_episode_values(
    traj,
    (traj.actions, traj.chunks, spec, traj.valid, traj.chunk_valid, control_hz, hf_cutoff),
    num_subtasks,
  )
  summary = metrics_lib.summarize(per_episode)
  row = {"success": float(metrics_lib.success_rate(traj.success))}
  row.update(
    {k: summary[k]["mean"] for k in per_episode if k == "avg_len" or k.startswith("len>=")}
  )
  row.update({k: float(means[k]) for k in metrics_lib.METRIC_KEYS})
  row["num_episodes"] = int(means["num_episodes"])
  row["mean_return"] = summary["mean_return"]["mean"]
  row.update({k: summary[k]["mean"] for k in per_episode if k.startswith("final/")})
  spread = {k: summary[k]["sem"] for k in per_episode}
  ci95 = {k: summary[k]["ci95"] for k in per_episode}
  counts = {k: summary[k]["n"] for k in per_episode}
  row["prediction_age"] = mean_prediction_age(ex, horizon)
  if call_times is not None:
    row["arl"] = timing.arl(call_times, spec)
  return row, spread, ci95, counts


def _markdown(table, ci95) -> str:
  """The table without ``final/*``, ``mean_return`` and ``num_episodes``, mean ± 95% CI."""
  shown = {
    name: {
      k: v
      for k, v in row.items()
      if not k.startswith("final/") and k not in ("mean_return", "num_episodes")
    }
    for name, row in table.items()
  }
  return tables.to_markdown(shown, spread=ci95)


__all__ = ["EvalResult", "evaluate", "eval_keys", "metrics_spec", "select", "EVAL_STREAM"]
