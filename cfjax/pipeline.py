"""The stages behind ``python -m cfjax.train``: run folder, demos, BC, AWAC, evaluation.

Each stage resumes from the run folder: demonstrations are generated once and kept in
``demos.hdf5``; BC and AWAC restore their newest good checkpoint (refusing one written for
another env, action size, chunk geometry, history length or network); a finished stage's
``*_final`` checkpoint is taken as is. The AWAC replay of online episodes is not checkpointed:
a resumed AWAC stage refills it from fresh rollouts of the restored policy.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import math
import os
import pathlib
import time
from typing import Any

import cfjax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import checkpoint as ckpt
from cfjax import data as data_lib
from cfjax import distributed
from cfjax import errors
from cfjax import evaluation
from cfjax import networks
from cfjax import provenance
from cfjax import report as report_lib
from cfjax import rollouts
from cfjax import train as train_lib
from cfjax.logging_utils import RunLogger

LOG = logging.getLogger("cfjax.train")


def is_main_process() -> bool:
  """Process 0 writes the run folder's files (config, demos, logs, report); with
  ``--distributed`` every process runs the same program and Orbax coordinates checkpoints."""
  return jax.process_index() == 0


def default_out(config) -> str:
  """The run folder when ``--out`` is not given: ``runs/<env>-<preset>-s<seed>`` (relative to
  the working directory)."""
  return str(pathlib.Path("runs") / f"{config.env}-{config.preset}-s{config.seed}")


def _run_dir(config) -> pathlib.Path:
  """``--out`` (or :func:`default_out`) resolved once to an absolute path: Orbax refuses
  relative checkpoint paths, and a later ``chdir`` must not move the run."""
  return pathlib.Path(config.out or default_out(config)).expanduser().absolute()


# Keys of config.json that describe the folder rather than configure the run.
_FOLDER_KEYS = ("out_given",)


def _resumed_config(config, run_dir: pathlib.Path, given) -> Any:
  """The stored config of ``run_dir`` with the allowed flags of this call applied; refuses a
  flag that conflicts with the stored run, naming it."""
  config_path = run_dir / "config.json"
  if not config_path.is_file():
    raise errors.RunFolderError(
        f"--resume: no run to resume in {run_dir} (no config.json); start it without --resume")
  try:
    on_disk = ckpt.read_json(config_path)
    if not isinstance(on_disk, dict):
      raise ValueError("it does not hold a JSON object")
    stored = {k: v for k, v in on_disk.items() if k not in _FOLDER_KEYS}
    stored.update(resume=True, out=str(run_dir))
    resumed = train_lib.TrainConfig(**stored)
  except (TypeError, ValueError, OSError) as e:
    raise errors.RunFolderError(
        f"--resume: {config_path} is not a valid run config ({e}); restore it or start a new "
        "run in another --out") from None
  wanted = config.to_dict()
  changed = {k for k in frozenset(given or ()) - set(train_lib.RUN_LOCATION)
             if wanted[k] != stored[k]}
  conflicts = sorted(changed - set(train_lib.RESUME_MAY_CHANGE))
  if conflicts:
    listed = ", ".join(f"--{k.replace('_', '-')}={wanted[k]} (the run has {stored[k]!r})"
                       for k in conflicts)
    raise errors.RunConfigError(
        f"--resume: {listed} conflict with the run in {run_dir}; drop them to resume it, or "
        f"start a new run in another --out. Flags that may change on resume: "
        + ", ".join("--" + k.replace("_", "-") for k in train_lib.RESUME_MAY_CHANGE))
  if changed:
    resumed = train_lib.TrainConfig(**{**resumed.to_dict(), **{k: wanted[k] for k in changed}})
    if is_main_process():
      ckpt.write_json_atomic(config_path, {**on_disk, **{k: wanted[k] for k in changed}})
  return resumed


def check_startable(config) -> None:
  """Refuses, before anything is written, a run that cannot start: an unknown env or a
  ``--demos`` file that does not exist."""
  import envs  # pylint: disable=import-outside-toplevel
  if config.env not in envs.registered():
    raise errors.RunConfigError(
        f"--env={config.env!r} is not a registered env; choose one of "
        f"{', '.join(envs.registered())}")
  if config.demos and not pathlib.Path(config.demos).expanduser().is_file():
    raise errors.RunConfigError(f"--demos={config.demos!r}: no such file")


def _is_failed_start(run_dir: pathlib.Path) -> bool:
  """A folder whose start stopped before it made demos or checkpoints: safe to start over."""
  checkpoints = run_dir / "checkpoints"
  has_checkpoint = checkpoints.is_dir() and any(checkpoints.glob("*/*"))
  return not (run_dir / "demos.hdf5").exists() and not has_checkpoint


def prepare_run_dir(config, given=None) -> tuple[pathlib.Path, Any]:
  """Creates or reopens the run folder; on --resume the stored config is the run's config.

  A new run is checked (:func:`check_startable`) before its folder is written, and a folder
  left by a start that failed before any demos or checkpoint were saved is started over.
  ``given``: see :func:`cfjax.train.train`.
  """
  run_dir = _run_dir(config)
  if config.resume:
    config = _resumed_config(config, run_dir, given)
    check_startable(config)
    return run_dir, config
  check_startable(config)
  given_out = config.out
  config = train_lib.TrainConfig(**{**config.to_dict(), "out": str(run_dir)})
  if not is_main_process():  # process 0 checks and writes the folder
    return run_dir, config
  config_path = run_dir / "config.json"
  if config_path.exists() and not _is_failed_start(run_dir):
    raise errors.RunFolderError(
        f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
  try:
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt.write_json_atomic(config_path, {**config.to_dict(), "out_given": given_out})
  except OSError as e:
    raise errors.RunFolderError(
        f"cannot write the run folder {run_dir} (--out={given_out or default_out(config)!r}): "
        f"{e.strerror or e}") from None
  return run_dir, config


@contextlib.contextmanager
def run_lock(run_dir: pathlib.Path):
  """Holds an exclusive lock on ``run_dir/.lock`` for the run's life (``fcntl.flock``: the
  kernel drops it when the holder dies, so a stale lock never blocks a resume). A second run
  on the same folder stops at once, naming the holder's PID."""
  if not is_main_process():
    yield
    return
  path = run_dir / ".lock"
  handle = open(path, "a+", encoding="utf-8")  # noqa: SIM115  (held for the run's life)
  try:
    try:
      fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      handle.seek(0)
      holder = handle.read().strip() or "unknown"
      raise errors.RunLockedError(
          f"{run_dir} is in use by another run (PID {holder}); wait for it to finish or stop "
          "it, then --resume") from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    yield
  finally:
    handle.close()  # releases the lock


def record_provenance(run_dir: pathlib.Path, resumed: bool) -> dict:
  """Appends this start's :func:`cfjax.provenance.describe` to ``provenance.json`` (a list,
  one entry per start or resume) and returns it."""
  record = {"resumed": bool(resumed), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **provenance.describe()}
  path = run_dir / "provenance.json"
  history = []
  if path.is_file():
    try:
      history = list(ckpt.read_json(path))
    except (ValueError, TypeError):
      history = []  # a garbled record is replaced, never a reason to stop the run
  if is_main_process():
    ckpt.write_json_atomic(path, history + [record])
  return record


def demonstrations(config, env, run_dir: pathlib.Path, log: RunLogger) -> data_lib.DemoSet:
  """Loads ``demos.hdf5`` of the run, or ``--demos``, or runs the expert (then saves)."""
  path = run_dir / "demos.hdf5"
  expect = dict(env_name=config.env, obs_size=env.observation_size,
                action_size=env.action_size)
  if path.is_file():
    demos = data_lib.load_demos(path, **expect)
    log.info(f"demos: {demos.num_episodes} episodes from {path}")
    return demos
  if config.demos:
    demos = data_lib.load_demos(config.demos, **expect)
    log.info(f"demos: {demos.num_episodes} episodes from {config.demos}")
  else:
    start = time.time()
    key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1)
    demos = generate(config, env, key)
    attrs = demos.attrs
    log.info(f"demos: expert kept {demos.num_episodes}/{config.num_demos} episodes "
             f"(success {attrs.get('success_rate', float('nan')):.1%}) in "
             f"{time.time() - start:.0f}s")
    log.scalars("demos", 0, {"expert_success": float(attrs.get("success_rate", 0.0)),
                             "kept": float(demos.num_episodes)})
  if demos.num_episodes == 0:
    raise ValueError("no successful demonstrations to train on")
  if is_main_process():
    data_lib.save_demos(path, demos)
  return demos


def generate(config, env, key) -> data_lib.DemoSet:
  """The expert's demonstrations for ``config`` (with ``--demo-action-noise`` the expert acts
  in a copy of the env that perturbs its actions; the clean expert actions are recorded)."""
  import envs  # pylint: disable=import-outside-toplevel
  if config.demo_action_noise > 0:
    env = envs.make(config.env, action_noise=config.demo_action_noise)
  loop = "host" if train_lib.rollout_loop(config) == "host" else "scan"
  return data_lib.generate_demos(env, key, config.num_demos, batch_size=config.demo_batch,
                                 env_name=config.env, loop=loop,
                                 attrs={"action_noise": config.demo_action_noise})


def _meta(config, env, net_config, stage_extra: dict | None = None) -> dict:
  return ckpt.make_meta(env=config.env, observation_size=env.observation_size,
                        action_size=env.action_size, spec=config.spec,
                        history_length=config.history_len, network=net_config.to_dict(),
                        run_config=config.to_dict(), **(stage_extra or {}))


def _check_finite(stage: str, step: int, metrics: dict, manager) -> None:
  bad = {k: float(v) for k, v in metrics.items() if not math.isfinite(float(v))}
  if bad:
    found = ckpt.latest(manager)
    last = (f"the last good checkpoint is {found[1]['stage']} step {found[0]}" if found
            else "no checkpoint was written yet")
    raise errors.NonFiniteLossError(
        f"non-finite loss in stage {stage} at step {step} ({bad}); the run stopped and "
        f"{last} in {manager.directory}")


def _resume_stage(manager, stage: str, state, expect: dict, log: RunLogger):
  """Restores ``stage``'s ``*_final`` checkpoint, else its newest good one, into ``state``.

  Returns:
    ``(state, step, finished)``: ``step`` 0 and ``state`` unchanged when nothing was saved;
    ``finished`` when the stage's final checkpoint exists (the stage is skipped).
  """
  final = ckpt.restore_latest(manager, state, expect=expect, stage=f"{stage}_final")
  if final is not None:  # (an unreadable final is set aside; the stage's own ones follow)
    log.info(f"{stage}: finished earlier (step {final[0]}); using {stage}_final")
    return final[1], final[0], True
  found = ckpt.restore_latest(manager, state, expect=expect, stage=stage)
  if found is None:
    log.drop(stage)  # rows of a start killed before its first checkpoint
    return state, 0, False
  step, state, _ = found
  dropped = log.drop(stage, after_step=step)
  log.info(f"{stage}: resumed from step {step}"
           + (f" (dropped {dropped} metrics.jsonl rows logged after it)" if dropped else ""))
  return state, step, False


def build_networks(config, env, demos: data_lib.DemoSet):
  """``(policy, critics)`` of the run (``train.network_config``: normalisers from ``demos``)."""
  net_config = train_lib.network_config(config, demos, env)
  sizes = (env.observation_size, env.action_size, env.vocab)
  return networks.make_policy(net_config, *sizes), networks.make_critics(net_config, *sizes)


def restore_finished(run_dir, stage: str):
  """Reopens a run folder and restores its ``bc_final`` or ``awac_final`` checkpoint.

  Returns ``(config, env, demos, policy, critics, params)``: the run's stored config, its
  env, ``demos.hdf5``, the networks they rebuild and the stage's policy params.
  """
  import envs  # pylint: disable=import-outside-toplevel
  if stage not in ("bc_final", "awac_final"):
    raise ValueError(f"stage must be 'bc_final' or 'awac_final', got {stage!r}")
  run_dir, config = prepare_run_dir(train_lib.TrainConfig(out=str(run_dir), resume=True))
  env = envs.make(config.env)
  demos = data_lib.load_demos(run_dir / "demos.hdf5", env_name=config.env)
  policy, critics = build_networks(config, env, demos)
  if stage == "bc_final":
    target = bc_lib.init_bc_state(policy, jax.random.PRNGKey(0), train_lib._bc_config(config))  # pylint: disable=protected-access
  else:
    target = awac_lib.init_awac_state(critics, policy.init(jax.random.PRNGKey(0)),
                                      jax.random.PRNGKey(1), train_lib._awac_config(config))  # pylint: disable=protected-access
  with ckpt.open_run_checkpoints(run_dir, create=False) as manager:
    found = ckpt.latest(manager, stage)
    if found is None:
      raise errors.RunFolderError(f"{run_dir} has no {stage} checkpoint")
    state, _ = ckpt.restore(manager, found[0], target, stage=stage)
  return config, env, demos, policy, critics, state.params


def make_run_mesh(config):
  """The run's data mesh (``--devices``), or None for one device."""
  if config.devices == 1:
    return None
  mesh = distributed.make_mesh(config.devices)
  for name in train_lib.MESH_BATCHES:
    distributed.check_batch_size(getattr(config, name), mesh, f"--{name.replace('_', '-')}")
  return mesh


def _on_mesh(tree, mesh):
  return tree if mesh is None else distributed.replicate(tree, mesh)


def run_bc(config, env, policy, demos, manager, log: RunLogger, mesh=None):
  """The BC stage; returns the trained policy params (resuming from checkpoints)."""
  bc_config = train_lib._bc_config(config)  # pylint: disable=protected-access
  spec = config.spec
  meta = _meta(config, env, policy.config)
  expect = ckpt.expect_from(meta)
  init_key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 2)
  state = _on_mesh(bc_lib.init_bc_state(policy, init_key, bc_config), mesh)
  state, _, finished = _resume_stage(manager, "bc", state, expect, log)
  if finished:
    return state.params
  update = bc_lib.make_bc_update(policy, spec, bc_config, mesh=mesh)
  demos_jax = _on_mesh(demos.as_jax(), mesh)
  step = int(state.step)
  key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 3)
  with log.progress("bc", total=config.bc_steps, initial=step) as bar:
    while step < config.bc_steps:
      state, metrics = update(state, demos_jax, _on_mesh(jax.random.fold_in(key, step), mesh))
      step = int(state.step)
      metrics = {k: float(v) for k, v in metrics.items()}
      _check_finite("bc", step, metrics, manager)
      bar.update(bc_config.updates_per_call)
      log.scalars("bc", step, metrics, line_keys=("bc/loss", "bc/mean_abs_err", "seam/loss",
                                                  "bc/alpha"))
      if step % config.ckpt_every < bc_config.updates_per_call or step >= config.bc_steps:
        ckpt.save(manager, step, stage="bc", state_pytree=state, meta=meta)
  ckpt.save(manager, step, stage="bc_final", state_pytree=state, meta=meta)
  return state.params


def run_awac(config, env, policy, critics, params, demos, manager, log: RunLogger,
             mesh=None):
  """The AWAC stage from BC params; returns the fine-tuned params."""
  if config.awac_iters == 0:
    return params
  awac_config = train_lib._awac_config(config)  # pylint: disable=protected-access
  meta = _meta(config, env, policy.config)
  expect = ckpt.expect_from(meta)
  key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 4)
  state = _on_mesh(awac_lib.init_awac_state(critics, params, jax.random.fold_in(key, 0),
                                            awac_config), mesh)
  state, iteration, finished = _resume_stage(manager, "awac", state, expect, log)
  if finished:
    return state.params
  executor = train_lib.executors(config)["chunkflow"]
  collect = rollouts.make_rollout(env, policy, executor, horizon=env.horizon,
                                  history_len=config.history_len, deterministic=False,
                                  record_obs=True, loop=train_lib.rollout_loop(config),
                                  noise_scale=config.awac_noise_scale)
  demo_eps = _on_mesh(awac_lib.episodes_from_demos(demos), mesh)
  replay = None
  update = awac_lib.make_awac_update(policy, critics, config.spec, awac_config, mesh=mesh)
  with log.progress("awac", total=config.awac_iters, initial=iteration) as bar:
    while iteration < config.awac_iters:
      iteration += 1
      collect_key = jax.random.fold_in(key, iteration)
      if mesh is None:
        traj = collect(state.params, collect_key, config.num_envs)
      else:  # the env batch split over the mesh; the replay is kept replicated
        traj = distributed.sharded_rollout(collect, state.params, collect_key, config.num_envs,
                                           mesh)
      episodes = awac_lib.episodes_from_trajectory(traj)
      if replay is None:
        replay = awac_lib.init_replay(config.replay_episodes, episodes)
      replay = _on_mesh(awac_lib.add_episodes(replay, episodes), mesh)
      state, metrics = update(state, demo_eps, replay,
                              _on_mesh(jax.random.fold_in(key, 10_000 + iteration), mesh))
      metrics = {k: float(v) for k, v in metrics.items()}
      metrics["rollout/success"] = float(jnp.mean(traj.success))
      _check_finite("awac", iteration, metrics, manager)
      bar.update(1)
      log.scalars("awac", iteration, metrics,
                  line_keys=("rollout/success", "awac/loss", "critic/q_loss", "awac/adv_mean",
                             "awac/kl"))
      ckpt.save(manager, iteration, stage="awac", state_pytree=state, meta=meta)
  ckpt.save(manager, iteration, stage="awac_final", state_pytree=state, meta=meta)
  return state.params


def run(config, given=None) -> dict:
  """The whole pipeline (see :mod:`cfjax.train`); ``given`` as in :func:`cfjax.train.train`."""

  if config.distributed:
    distributed.initialize_distributed()
  run_dir, config = prepare_run_dir(config, given)
  with run_lock(run_dir):
    return _run_locked(config, run_dir)


def _run_locked(config, run_dir: pathlib.Path) -> dict:
  import envs  # pylint: disable=import-outside-toplevel
  mesh = make_run_mesh(config)
  started = time.time()
  origin = record_provenance(run_dir, config.resume)
  with RunLogger(run_dir, write_files=is_main_process()) as log:
    log.info(f"run folder {run_dir} ({'resumed' if config.resume else 'new'}); "
             f"devices {jax.devices()}; mesh {'none' if mesh is None else mesh.shape}; "
             f"rollout loop {train_lib.rollout_loop(config)}; "
             f"git {origin['git']['commit']}{' (dirty)' if origin['git']['dirty'] else ''}")
    env = envs.make(config.env)
    demos = demonstrations(config, env, run_dir, log)
    policy, critics = build_networks(config, env, demos)
    with ckpt.open_run_checkpoints(run_dir, max_to_keep=config.keep) as manager:
      bc_params = run_bc(config, env, policy, demos, manager, log, mesh)
      eval_kw = dict(num_envs=config.eval_envs, seed=config.seed + train_lib.EVAL_SEED_OFFSET,
                     horizon=env.horizon, loop=train_lib.rollout_loop(config), mesh=mesh)
      executors = train_lib.executors(config)
      log.info("evaluating the BC policy")
      bc_eval = evaluation.evaluate(env, policy, bc_params,
                                    executors={"chunkflow": executors["chunkflow"]}, **eval_kw)
      log.drop("eval_bc")  # one evaluation record per run, the newest
      log.scalars("eval_bc", 0, flat_eval_record(bc_eval), line_keys=("chunkflow/success",))
      params = run_awac(config, env, policy, critics, bc_params, demos, manager, log, mesh)
      log.info("evaluating the final policy with every executor")
      final_eval = evaluation.evaluate(env, policy, params, executors=executors,
                                       return_trajectories=True, measure_arl=True, **eval_kw)
      log.drop("eval")
      log.scalars("eval", 0, flat_eval_record(final_eval),
                  line_keys=[f"{name}/success" for name in final_eval.table])
    elapsed = time.time() - started
    report = run_dir / "report.md"
    if is_main_process():
      report = report_lib.write_report(run_dir, config, env, final_eval, bc_eval, elapsed,
                                       provenance=origin)
    log.info(f"done in {elapsed / 60:.1f} min; report {report}")
  return {"run_dir": str(run_dir), "report": str(report), "results": final_eval.table,
          "bc_results": bc_eval.table, "elapsed_s": elapsed, "config": config}


def flat_eval_record(result: evaluation.EvalResult) -> dict:
  """One flat metrics.jsonl record of an evaluation: ``<executor>/<metric>`` (the mean),
  ``<executor>/<metric>/sem``, ``<executor>/<metric>/ci95`` (half-width) and
  ``<executor>/<metric>/n`` (episodes where the value is defined)."""
  out = {}
  for name, row in result.table.items():
    for metric, value in row.items():
      if not np.isscalar(value):
        continue
      out[f"{name}/{metric}"] = float(value)
      for part, source in (("sem", result.spread), ("ci95", result.ci95),
                           ("n", result.counts)):
        if metric in source.get(name, {}):
          out[f"{name}/{metric}/{part}"] = float(source[name][metric])
  return out
