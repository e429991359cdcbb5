"""The stages behind ``python -m cfjax.train``: demos, BC, AWAC, evaluation, report (the
run folder is opened by :mod:`cfjax.run_start`).

Every stage takes its part of the run's :class:`cfjax.plan.RunPlan` and an optional
``progress_fn(stage, step, metrics)`` (called with the same flat float metrics the stage logs,
as Brax's ``train(progress_fn=...)``), so sweeps and the paper-table runner call the stages
rather than re-implementing them. A stage given no checkpoint manager (``manager=None``) trains
from scratch and saves nothing.

Each stage resumes from the run folder: demonstrations are generated once and kept in
``demos.hdf5``; BC and AWAC restore their newest good checkpoint (refusing one written for
another env, action size, chunk geometry, history length or network); a finished stage's
``*_final`` checkpoint is taken as is. The AWAC replay of online episodes is not checkpointed:
a resumed AWAC stage refills it from fresh rollouts of the restored policy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import pathlib
import time

import jax
import jax.numpy as jnp

import envs
from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import checkpoint as ckpt
from cfjax import config as config_lib
from cfjax import data as data_lib
from cfjax.data import replay as replay_lib
from cfjax import distributed
from cfjax import errors
from cfjax import evaluation
from cfjax import fileio
from cfjax import heads
from cfjax import interrupts
from cfjax import networks
from cfjax import report as report_lib
from cfjax import rollouts
from cfjax import video as video_lib
from cfjax.logging_utils import RunLogger
from cfjax import plan as plan_lib
from cfjax import run_folder
from cfjax import run_start
from cfjax import stage_report
from cfjax.run_start import is_main_process
from cfjax import run_env
from cfjax import critics as critics_lib

LOG = logging.getLogger("cfjax.train")


@contextlib.contextmanager
def _timed(into: dict[str, float], name: str):
  """Adds the wall time of the block to ``into[name]`` (seconds)."""
  start = time.time()
  try:
    yield
  finally:
    into[name] = into.get(name, 0.0) + time.time() - start


def demonstrations(
  plan: plan_lib.DemoPlan,
  env,
  run_dir: pathlib.Path | None,
  log: RunLogger | None = None,
  progress_fn: stage_report.ProgressFn | None = None,
) -> data_lib.DemoSet:
  """The demonstrations stage: ``run_dir``'s demos file if it exists, else ``plan.file``
  (``--demos``), else the expert's (:func:`generate`); saved to the run folder (when
  ``run_dir`` is given). ``progress_fn("demos", 0, {"expert_success", "kept"})`` after the
  expert ran."""
  path = None if run_dir is None else run_folder.RunFolder(run_dir).demos
  expect = dict(env_name=plan.env, obs_size=env.observation_size, action_size=env.action_size)
  if path is not None and path.is_file():
    demos = data_lib.load_demos(path, **expect)
    stage_report.info(log, f"demos: {demos.num_episodes} episodes from {path}")
    return demos
  if plan.file:
    demos = data_lib.load_demos(plan.file, **expect)
    stage_report.info(log, f"demos: {demos.num_episodes} episodes from {plan.file}")
  else:
    start = time.time()
    demos = generate(plan, env)
    attrs = demos.attrs
    stage_report.info(
      log,
      f"demos: expert kept {demos.num_episodes}/{plan.num_episodes} episodes "
      f"(success {attrs.get('success_rate', float('nan')):.1%}) in "
      f"{time.time() - start:.0f}s",
    )
    stage_report.report(
      log,
      progress_fn,
      "demos",
      0,
      {"expert_success": float(attrs.get("success_rate", 0.0)), "kept": float(demos.num_episodes)},
    )
  if demos.num_episodes == 0:
    raise ValueError("no successful demonstrations to train on")
  if path is not None and is_main_process():
    data_lib.save_demos(path, demos)
  return demos


def generate(plan: plan_lib.DemoPlan, env) -> data_lib.DemoSet:
  """The expert's demonstrations of ``plan`` (with an action noise the expert acts in a copy of
  the env that perturbs its actions; the clean expert actions are recorded)."""
  if plan.action_noise > 0:
    env = envs.make(plan.env, **{**plan.env_options, "action_noise": plan.action_noise})
  return data_lib.generate_demos(
    env,
    plan.key,
    plan.num_episodes,
    batch_size=plan.batch_size,
    env_name=plan.env,
    loop=plan.loop,
    attrs={"action_noise": plan.action_noise},
  )


def run_meta(config, env, net_config, stage_extra: dict | None = None) -> dict:
  """The checkpoint meta of a run (:func:`cfjax.checkpoint.make_meta`): what a checkpoint must
  match to be restored, and the whole run config."""
  return ckpt.make_meta(
    env=config.env,
    observation_size=env.observation_size,
    action_size=env.action_size,
    spec=config.spec,
    history_length=config.history_len,
    network=net_config.to_dict(),
    run_config=config.to_dict(),
    **(stage_extra or {}),
  )


def _check_finite(stage: str, step: int, metrics: dict, manager) -> None:
  bad = {k: float(v) for k, v in metrics.items() if not math.isfinite(float(v))}
  if not bad:
    return
  if manager is None:
    last = "no checkpoints are kept (no checkpoint manager)"
  else:
    found = ckpt.latest(manager)
    last = (
      f"the last good checkpoint is {found[1]['stage']} step {found[0]}"
      if found
      else "no checkpoint was written yet"
    ) + f" in {manager.directory}"
  raise errors.NonFiniteLossError(
    f"non-finite loss in stage {stage} at step {step} ({bad}); the run stopped and {last}"
  )


def stored_meta_as_read(meta: dict) -> dict:
  """A checkpoint's meta with its network config as this code reads it
  (:meth:`cfjax.networks.NetworkConfig.from_dict`: a field added since the checkpoint was
  written takes what those runs did), so a run resumes across a newer network field."""
  if not isinstance(meta.get("network"), dict):
    return meta
  return {**meta, "network": networks.NetworkConfig.from_dict(meta["network"]).to_dict()}


def _resume_stage(manager, stage: str, state, expect: dict, log: RunLogger | None):
  """Restores ``stage``'s ``*_final`` checkpoint, else its newest good one, into ``state``.

  Returns:
    ``(state, step, finished)``: ``step`` 0 and ``state`` unchanged when nothing was saved (or
    ``manager`` is None); ``finished`` when the stage's final checkpoint exists (the stage is
    skipped).
  """
  if manager is None:
    return state, 0, False
  restore = functools.partial(ckpt.restore_latest, expect=expect, read_meta=stored_meta_as_read)
  final = restore(manager, state, stage=f"{stage}_final")
  if final is not None:  # (an unreadable final is set aside; the stage's own ones follow)
    stage_report.info(log, f"{stage}: finished earlier (step {final[0]}); using {stage}_final")
    return final[1], final[0], True
  found = restore(manager, state, stage=stage)
  if found is None:
    if log is not None:
      log.drop(stage)  # rows of a start killed before its first checkpoint
    return state, 0, False
  step, state, _ = found
  dropped = log.drop(stage, after_step=step) if log is not None else 0
  stage_report.info(
    log,
    f"{stage}: resumed from step {step}"
    + (f" (dropped {dropped} metrics.jsonl rows logged after it)" if dropped else ""),
  )
  return state, step, False


def _save(manager, step: int, stage: str, state, meta: dict) -> None:
  if manager is not None:
    ckpt.save(manager, step, stage=stage, state_pytree=state, meta=meta)


def build_networks(config, env, demos: data_lib.DemoSet):
  """``(policy, critics)`` of the run (``config.network_config``: normalisers from ``demos``)."""
  return networks_of(config_lib.network_config(config, demos, env), env)


def networks_of(net_config: networks.NetworkConfig, env):
  """``(policy, critics)`` with ``net_config`` for ``env``'s observation, action and vocabulary."""
  sizes = (env.observation_size, env.action_size, env.vocab)
  return heads.make_policy(net_config, *sizes), critics_lib.make_critics(net_config, *sizes)


def make_run_mesh(config):
  """The run's data mesh (``--devices``), or None for one device."""
  if config.devices == 1:
    return None
  mesh = distributed.make_mesh(config.devices)
  for name in config_lib.MESH_BATCHES:
    distributed.check_batch_size(getattr(config, name), mesh, f"--{name.replace('_', '-')}")
  return mesh


def _on_mesh(tree, mesh):
  return tree if mesh is None else distributed.replicate(tree, mesh)


BC_LINE_KEYS = ("bc/loss", "bc/mae", "seam/loss", "bc/alpha")
AWAC_LINE_KEYS = ("rollout/success", "awac/loss", "critic/q_loss", "awac/adv_mean", "awac/kl")


def run_bc(
  plan: plan_lib.BCPlan,
  policy,
  demos,
  manager=None,
  meta: dict | None = None,
  log: RunLogger | None = None,
  mesh=None,
  progress_fn: stage_report.ProgressFn | None = None,
):
  """The BC stage of ``plan`` (:attr:`cfjax.plan.RunPlan.bc`); returns the trained params.

  With a checkpoint ``manager`` (and the run's ``meta``, :func:`run_meta`) it resumes from the
  stage's newest good checkpoint and saves every ``plan.ckpt_every`` updates and at the end
  (``bc_final``). ``progress_fn("bc", step, metrics)`` after every jitted call.
  """
  bc_config = plan.config
  _check_meta(manager, meta)
  state = _on_mesh(bc_lib.init_bc_state(policy, plan.init_key, bc_config), mesh)
  state, _, finished = _resume_stage(manager, "bc", state, _expect(meta), log)
  if finished:
    return state.params
  update = bc_lib.make_bc_update(policy, plan.spec, bc_config, mesh=mesh)
  demos_jax = _on_mesh(demos.as_jax(), mesh)
  step = int(state.step)
  with stage_report.progress_bar(log, "bc", plan.steps, step) as bar, interrupts.deferred():
    while step < plan.steps:
      state, metrics = update(state, demos_jax, _on_mesh(plan.update_key(step), mesh))
      step = int(state.step)
      metrics = {k: float(v) for k, v in metrics.items()}
      _check_finite("bc", step, metrics, manager)
      bar.update(bc_config.updates_per_call)
      stage_report.report(log, progress_fn, "bc", step, metrics, BC_LINE_KEYS)
      stop = interrupts.requested() is not None and step < plan.steps
      if stop or step % plan.ckpt_every < bc_config.updates_per_call or step >= plan.steps:
        _save(manager, step, "bc", state, meta)
      if stop:
        _stop(manager, f"BC step {step} of {plan.steps}")
    _save(manager, step, "bc_final", state, meta)
    if interrupts.requested():
      _stop(manager, "the finished BC stage (bc_final)")
  return state.params


def _stop(manager, what: str) -> None:
  """Raises :class:`cfjax.interrupts.RunInterrupted` naming what the stage saved."""
  saved = f"saved {what}" if manager is not None else f"stopped at {what}, nothing saved"
  raise interrupts.RunInterrupted(saved, interrupts.requested())


def _check_meta(manager, meta) -> None:
  if manager is not None and meta is None:
    raise ValueError("a stage with a checkpoint manager needs the run's meta (pipeline.run_meta)")


def _expect(meta):
  return None if meta is None else ckpt.expect_from(meta)


def _awac_collect(plan: plan_lib.AWACPlan, env, policy):
  """The AWAC stage's rollout: its executor, sampled actions, observations kept."""
  return rollouts.make_rollout(
    env,
    policy,
    plan.executor,
    horizon=env.horizon,
    deterministic=False,
    record_obs=True,
    loop=plan.loop,
    noise_scale=plan.noise_scale,
  )


def run_awac(
  plan: plan_lib.AWACPlan,
  env,
  policy,
  critics,
  params,
  demos,
  manager=None,
  meta: dict | None = None,
  log: RunLogger | None = None,
  mesh=None,
  progress_fn: stage_report.ProgressFn | None = None,
):
  """The AWAC stage of ``plan`` (:attr:`cfjax.plan.RunPlan.awac`) from BC ``params``; returns
  the fine-tuned params.

  Each iteration rolls out ``plan.num_envs`` episodes of the current policy, adds them to the
  online replay and runs the updates; ``progress_fn("awac", iteration, metrics)`` after each
  (with ``rollout/success``). Checkpoints as in :func:`run_bc`, one per iteration.
  """
  if plan.iterations == 0:
    return params
  _check_meta(manager, meta)
  state = _on_mesh(awac_lib.init_awac_state(critics, params, plan.init_key(), plan.config), mesh)
  state, iteration, finished = _resume_stage(manager, "awac", state, _expect(meta), log)
  if finished:
    return state.params
  collect = _awac_collect(plan, env, policy)
  demo_eps = _on_mesh(replay_lib.episodes_from_demos(demos), mesh)
  replay = None
  update = awac_lib.make_awac_update(policy, critics, plan.spec, plan.config, mesh=mesh)
  with (
    stage_report.progress_bar(log, "awac", plan.iterations, iteration) as bar,
    interrupts.deferred(),
  ):
    while iteration < plan.iterations:
      iteration += 1
      collect_key = plan.collect_key(iteration)
      if mesh is None:
        traj = collect(state.params, collect_key, plan.num_envs)
      else:  # the env batch split over the mesh; the replay is kept replicated
        traj = distributed.sharded_rollout(collect, state.params, collect_key, plan.num_envs, mesh)
      episodes = replay_lib.episodes_from_trajectory(traj)
      if replay is None:
        replay = replay_lib.init_replay(plan.replay_episodes, episodes)
      replay = _on_mesh(replay_lib.add_episodes(replay, episodes), mesh)
      state, metrics = update(state, demo_eps, replay, _on_mesh(plan.update_key(iteration), mesh))
      metrics = {k: float(v) for k, v in metrics.items()}
      metrics["rollout/success"] = float(jnp.mean(traj.success))
      _check_finite("awac", iteration, metrics, manager)
      bar.update(1)
      stage_report.report(log, progress_fn, "awac", iteration, metrics, AWAC_LINE_KEYS)
      _save(manager, iteration, "awac", state, meta)
      if interrupts.requested() and iteration < plan.iterations:
        # The online replay is not checkpointed: a resume refills it from fresh rollouts of
        # the restored policy (docs/design.md §8).
        _stop(manager, f"AWAC iteration {iteration} of {plan.iterations} (not its replay)")
    _save(manager, iteration, "awac_final", state, meta)
    if interrupts.requested():
      _stop(manager, "the finished AWAC stage (awac_final)")
  return state.params


def evaluate_run(
  plan: plan_lib.EvalPlan,
  env,
  policy,
  params,
  *,
  stage: str = "eval",
  log: RunLogger | None = None,
  mesh=None,
  progress_fn: stage_report.ProgressFn | None = None,
  **kwargs,
) -> evaluation.EvalResult:
  """An evaluation stage: ``params`` under ``plan.executors`` on ``plan.num_envs`` held-out
  episodes of ``plan.seed`` with ``plan.loop`` (other executors or sizes:
  ``plan.replace(...)``). ``kwargs`` go to :func:`cfjax.evaluation.evaluate`
  (``return_trajectories``, ``measure_arl``, ``jitter``: default ``plan.jitter``, ...). Logs
  one ``stage`` record (replacing an earlier one) and calls ``progress_fn(stage, 0, record)``."""
  kwargs.setdefault("jitter", plan.jitter)
  result = evaluation.evaluate(
    env,
    policy,
    params,
    executors=dict(plan.executors),
    num_envs=plan.num_envs,
    seed=plan.seed,
    horizon=env.horizon,
    loop=plan.loop,
    mesh=mesh,
    **kwargs,
  )
  stage_report.report_eval(log, progress_fn, stage, result)
  return result


def run(config, given=None, progress_fn: stage_report.ProgressFn | None = None) -> dict:
  """The whole pipeline (see :mod:`cfjax.train`); ``given`` as in :func:`cfjax.train.train`;
  ``progress_fn(stage, step, metrics)`` is called by every stage (``demos``, ``bc``,
  ``eval_bc``, ``awac``, ``eval``)."""
  if config.distributed:
    distributed.initialize_distributed()
  with interrupts.handled():
    # --video: a GL backend must exist before anything is written or computed
    # (cfjax.video.gl_backend); a resumed run's --video is the stored one (or the new value).
    backend = None if config.resume else _gl_backend(config)
    run_dir, config = run_start.prepare_run_dir(config, given)
    finished = _finished(run_dir, config) if config.resume else None
    if finished is not None:  # nothing to do: the run's own results, not a re-evaluation
      return finished
    if config.resume:
      backend = _gl_backend(config)
    try:
      with run_start.run_lock(run_dir):
        return _run_locked(config, run_dir, progress_fn, backend)
    except OSError as e:
      reason = fileio.write_failure(e)
      if reason is None:
        raise
      raise errors.WriteError(
        f"cannot write {e.filename or run_dir}: {reason}; free space there (or fix its "
        "permissions), then --resume (everything already written stays)"
      ) from None
    except interrupts.RunInterrupted as e:
      raise interrupts.RunInterrupted(
        f"interrupted by {e.signal_name}: {e}; resume with: python -m cfjax.train "
        f"--out={run_dir} --resume",
        e.signal_name,
      ) from None


def _finished(run_dir: pathlib.Path, config) -> dict | None:
  """A finished run's results as :func:`run` returns them (its report and results.json as
  they were), or None when there is something to do: the run has not finished, or this
  resume changes what is evaluated (``--eval-envs``, ``--eval-executors``, ...: its results
  were made with another config)."""
  folder = run_folder.RunFolder(run_dir)
  if not (folder.is_finished and folder.report.is_file()):
    return None
  try:
    stored = fileio.read_json(folder.results)
  except (OSError, ValueError):
    return None  # an unreadable results.json is made again

  def what(values) -> dict:  # the config but where the run lives and whether it resumed
    return {k: v for k, v in dict(values).items() if k not in config_lib.RUN_LOCATION}

  if not isinstance(stored, dict) or what(stored.get("config") or {}) != what(config.to_dict()):
    return None
  print(f"{run_dir} finished earlier (nothing to resume); its report: {folder.report}")
  return {
    "run_dir": str(run_dir),
    "report": str(folder.report),
    "results": stored["final"],
    "bc_results": stored["bc"],
    "elapsed_s": stored.get("elapsed_s"),
    "stage_seconds": stored.get("stage_seconds", {}),
    "config": config,
  }


def _gl_backend(config) -> str | None:
  return video_lib.gl_backend() if config.video > 0 and is_main_process() else None


def _run_locked(
  config, run_dir: pathlib.Path, progress_fn: stage_report.ProgressFn | None, backend=None
) -> dict:
  mesh = make_run_mesh(config)
  plan = config_lib.plan(config)
  started = time.time()
  origin = run_start.record_provenance(run_dir, config.resume)
  with RunLogger(run_dir, write_files=is_main_process()) as log:
    log.info(
      f"run folder {run_dir} ({'resumed' if config.resume else 'new'}); "
      f"devices {jax.devices()}; mesh {'none' if mesh is None else mesh.shape}; "
      f"rollout loop {plan.loop}; "
      f"git {origin['git']['commit']}{' (dirty)' if origin['git']['dirty'] else ''}"
    )
    seconds: dict[str, float] = {}  # wall time per stage, compile included (this start's)
    env = run_env.make(config)
    with _timed(seconds, "demos"):
      demos = demonstrations(plan.demos, env, run_dir, log, progress_fn)
    policy, critics = build_networks(config, env, demos)
    meta = run_meta(config, env, policy.config)
    stage_kw = dict(log=log, mesh=mesh, progress_fn=progress_fn)
    with ckpt.open_run_checkpoints(run_dir, max_to_keep=config.keep) as manager:
      with _timed(seconds, "bc"):
        bc_params = run_bc(plan.bc, policy, demos, manager, meta, **stage_kw)
      bc_fit = bc_lib.fit_errors(policy, bc_params, demos, plan.bc.spec, plan.bc.fit_key)
      log.drop("bc_fit")
      stage_report.report(log, progress_fn, "bc_fit", 0, bc_fit)
      # --awac-iters=0: the final policy is the BC policy, and the final evaluation's
      # chunkflow row (same episodes and keys) is its BC evaluation; none runs twice.
      bc_is_final = plan.awac.iterations == 0
      if not bc_is_final:
        log.info("evaluating the BC policy")
        with _timed(seconds, "eval_bc"):
          bc_eval = evaluate_run(plan.bc_eval, env, policy, bc_params, stage="eval_bc", **stage_kw)
      with _timed(seconds, "awac"):
        params = run_awac(
          plan.awac, env, policy, critics, bc_params, demos, manager, meta, **stage_kw
        )
      log.info("evaluating the final policy with every executor")
      with _timed(seconds, "eval"):
        final_eval = evaluate_run(
          plan.eval,
          env,
          policy,
          params,
          weak_params=bc_params,  # BID's forward contrast (bid_contrast) against the BC policy
          return_trajectories=True,
          measure_arl=True,
          record_qpos=config.video > 0,  # the videos are of these episodes
          **stage_kw,
        )
      if bc_is_final:
        bc_eval = dataclasses.replace(
          evaluation.select(final_eval, ["chunkflow"]), trajectories=None
        )
        stage_report.report_eval(log, progress_fn, "eval_bc", bc_eval)
    if config.video > 0 and is_main_process():
      videos = run_folder.RunFolder(run_dir).videos
      log.info(f"rendering {config.video} episode(s) per executor into {videos}")
      with _timed(seconds, "video"):
        paths = video_lib.write_env_videos(
          env,
          final_eval.trajectories,
          videos,
          num=config.video,
          fmt=config.video_format,
          backend=backend,
        )
      log.info(f"videos: {', '.join(p.name for p in paths)}")
    log.drop("timing")
    stage_report.report(log, progress_fn, "timing", 0, {f"{k}_s": v for k, v in seconds.items()})
    elapsed = time.time() - started
    report = run_folder.RunFolder(run_dir).report
    if is_main_process():
      report = report_lib.write_report(
        run_dir,
        config,
        env,
        final_eval,
        bc_eval,
        elapsed,
        provenance=origin,
        stage_seconds=seconds,
        bc_fit=bc_fit,
      )
    log.info(f"done in {elapsed / 60:.1f} min; report {report}")
  return {
    "run_dir": str(run_dir),
    "report": str(report),
    "results": final_eval.table,
    "bc_results": bc_eval.table,
    "elapsed_s": elapsed,
    "stage_seconds": seconds,
    "config": config,
  }
