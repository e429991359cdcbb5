"""Reopening a finished run folder (``python -m cfjax.train``'s): the stage whose checkpoint is
its final policy, that checkpoint with the networks it was written with, and the BC params a
contrasting executor (BID's forward contrast) is evaluated against. Used by
``experiments.eval_checkpoint``, the paper tables and the diagnostics under ``experiments/``.
"""

from __future__ import annotations

import dataclasses

import jax

from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import checkpoint as ckpt
from cfjax import config as config_lib
from cfjax import data as data_lib
from cfjax import errors
from cfjax import networks
from cfjax import run_env
from cfjax import run_folder
from cfjax import run_start
from cfjax.pipeline import build_networks, networks_of


def final_stage(config) -> str:
  """The checkpoint stage holding the run's final policy: ``awac_final``, or ``bc_final`` for
  a run with ``--awac-iters=0``."""
  return "awac_final" if config.awac_iters > 0 else "bc_final"


def restore_finished(run_dir, stage: str):
  """Reopens a run folder and restores its ``bc_final`` or ``awac_final`` checkpoint.

  Returns ``(config, env, demos, policy, critics, params)``: the run's stored config, its
  env, ``demos.hdf5``, the networks the checkpoint was written with (its meta's network
  config, so a checkpoint from before a network field existed keeps that field's old
  behaviour) and the stage's policy params.
  """
  if stage not in ("bc_final", "awac_final"):
    raise ValueError(f"stage must be 'bc_final' or 'awac_final', got {stage!r}")
  run_dir, config = run_start.prepare_run_dir(config_lib.TrainConfig(out=str(run_dir), resume=True))
  env = run_env.make(config)
  demos_path = run_folder.RunFolder(run_dir).demos
  if not demos_path.is_file():
    raise errors.RunFolderError(
      f"{run_dir} has no {demos_path.name} (the networks' normalisers are built from it); "
      "restore it or --resume the run"
    )
  demos = data_lib.load_demos(demos_path, env_name=config.env)
  with ckpt.open_run_checkpoints(run_dir, create=False) as manager:
    found = ckpt.latest(manager, stage)
    if found is None:
      raise errors.RunFolderError(
        f"{run_dir} has no {stage} checkpoint (a run finishes its stages in order; one with "
        "--awac-iters=0 has bc_final only); --resume it or choose the other stage"
      )
    stored = found[1].get("network")
    if stored is None:
      policy, critics = build_networks(config, env, demos)
    else:
      policy, critics = networks_of(networks.NetworkConfig.from_dict(stored), env)
    if stage == "bc_final":
      target = bc_lib.init_bc_state(policy, jax.random.PRNGKey(0), config_lib.bc_config(config))
    else:
      target = awac_lib.init_awac_state(
        critics,
        policy.init(jax.random.PRNGKey(0)),
        jax.random.PRNGKey(1),
        config_lib.awac_config(config),
      )
    state, _ = ckpt.restore(manager, found[0], target, stage=stage)
  return config, env, demos, policy, critics, state.params


def with_flow_deterministic(policy, value: str):
  """``policy`` (a restored flow policy) with its deterministic chunk ``value``
  (``NetworkConfig.flow_deterministic``: ``"mean"`` or ``"ode"``); no parameter changes, so a
  checkpoint is evaluated under either. :class:`cfjax.errors.RunConfigError` for another head
  or value."""
  if value not in networks.FLOW_DETERMINISTIC:
    raise errors.RunConfigError(
      f"flow_deterministic must be one of {networks.FLOW_DETERMINISTIC}, got {value!r}"
    )
  if policy.config.head != "flow":
    raise errors.RunConfigError(
      f"flow_deterministic={value!r} needs a flow policy; this run has the "
      f"{policy.config.head} head"
    )
  return dataclasses.replace(
    policy, config=dataclasses.replace(policy.config, flow_deterministic=value)
  )


def contrast_params(run_dir, stage: str, executors):
  """The ``weak_params`` an evaluation of ``run_dir``'s ``stage`` policy needs for
  ``executors`` (``{name: Executor}``): its BC checkpoint's params when one of them contrasts
  (:attr:`cfjax.chunking.Executor.contrasts`, BID's forward contrast) and ``stage`` is
  ``awac_final``, else None. Refuses a contrasting executor at ``bc_final`` (nothing weaker)."""
  contrasting = [name for name, ex in executors.items() if ex.contrasts]
  if not contrasting:
    return None
  if stage != "awac_final":
    raise ValueError(
      f"executors {contrasting} contrast the AWAC policy against its BC checkpoint; the "
      f"{stage} policy has nothing weaker to contrast with"
    )
  return restore_finished(run_dir, "bc_final")[-1]
