"""The run's component configs, built from a :class:`cfjax.config.TrainConfig` ``c`` (read by
its fields only, so this module sits below :mod:`cfjax.config`, which re-exports each):
:func:`history_config`, :func:`bc_config`, :func:`awac_config`, :func:`network_config` and the
rollout loop (:func:`rollout_loop`)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import history as history_lib
from cfjax import losses
from cfjax import networks
from cfjax import normalization
from cfjax import rl_losses

if TYPE_CHECKING:
  from cfjax.data import DemoSet


def history_config(c) -> history_lib.HistoryConfig:
  warmup = c.alpha_warmup if c.alpha_warmup >= 0 else c.bc_steps // 5
  ramp = c.alpha_ramp if c.alpha_ramp >= 0 else (2 * c.bc_steps) // 5
  return history_lib.HistoryConfig(
    q=c.hist_drop, sigma=c.hist_noise, alpha_max=c.alpha_max, warmup_steps=warmup, ramp_steps=ramp
  )


def bc_config(c) -> bc_lib.BCConfig:
  loss = losses.SupervisedLossConfig(
    bc_kind=c.bc_loss,
    bc_beta=c.bc_beta,
    lambda_tv=c.lambda_tv,
    lambda_d2=c.lambda_d2,
    lambda_b=c.lambda_b,
  )
  return bc_lib.BCConfig(
    batch_size=c.bc_batch,
    learning_rate=c.bc_lr,
    ema_decay=c.ema_decay,
    lambda_prior=c.lambda_prior,
    updates_per_call=c.log_every,
    loss=loss,
    history=history_config(c),
    rtc_train_delay=c.rtc_train_delay,
  )


def awac_config(c) -> awac_lib.AWACConfig:
  smooth = 1.0 if c.awac_smoothness else 0.0
  loss = rl_losses.AWACLossConfig(
    temperature=c.temperature,
    w_max=c.w_max,
    lambda_tv=smooth * c.lambda_tv,
    lambda_d2=smooth * c.lambda_d2,
    lambda_b=smooth * c.lambda_b,
    beta_kl=c.beta_kl,
    lambda_h=c.lambda_h,
    expectile=c.expectile,
    discount=c.gamma,
  )
  return awac_lib.AWACConfig(
    batch_size=c.awac_batch,
    actor_lr=c.actor_lr,
    critic_lr=c.critic_lr,
    demo_fraction=c.demo_fraction,
    updates_per_call=c.awac_updates,
    lambda_prior=c.lambda_prior,
    log_std_floor=c.awac_log_std_floor,
    likelihood_positions=c.awac_likelihood_positions,
    loss=loss,
  )


def rollout_loop(c, backend: str | None = None) -> str:
  """The rollout loop the run uses: ``--rollout-loop``, with ``auto`` resolved by the JAX
  backend (``host`` on CPU, ``flat`` elsewhere)."""
  if c.rollout_loop != "auto":
    return c.rollout_loop
  if backend is None:
    import jax  # pylint: disable=import-outside-toplevel

    backend = jax.default_backend()
  return "host" if backend == "cpu" else "flat"


def network_config(c, demos: DemoSet | None = None, env: Any = None) -> networks.NetworkConfig:
  """The networks of the run.

  With ``--residual-actions`` (needs ``env``) the chunk means are relative to the observed
  joint positions (``env.residual_obs_index``). With ``--normalize`` (and ``demos``) the
  observation and action normalisers come from the demonstrations' valid steps; the action's
  from the policy's targets (relative ones with ``--residual-actions``). A run config field
  named as a NetworkConfig field (``--trunk``, ``--log-std-min``, every ``--flow-*`` flag)
  passes through as it is.
  """
  run_fields = {f.name for f in dataclasses.fields(c)}
  extra: dict[str, Any] = {
    f.name: getattr(c, f.name)
    for f in dataclasses.fields(networks.NetworkConfig)
    if f.name in run_fields
  }
  if c.residual_actions and env is not None:
    index = getattr(env, "residual_obs_index", None)
    if index is None:
      raise ValueError(f"--residual-actions: env {c.env!r} has no residual_obs_index")
    extra["residual_obs_index"] = tuple(index)
  if c.normalize and demos is not None:
    valid = np.arange(demos.max_steps)[None, :] < np.asarray(demos.length)[:, None]
    obs, targets = np.asarray(demos.obs), np.array(demos.actions)
    for a, i in enumerate(extra.get("residual_obs_index", ())):
      if i >= 0:
        targets[..., a] -= obs[..., i]
    extra.update(normalization.obs_normalizer(obs, valid))
    extra.update(normalization.action_normalizer(targets, valid))
  return networks.NetworkConfig(
    L=c.chunk_len,
    p=c.history_len,
    hidden_sizes=c.hidden_sizes,
    head=c.policy_head,
    **extra,
  )
