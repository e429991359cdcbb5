"""The critics of AWAC: twin Q on the decision state and one executed action, and the state
value V (docs/design.md §3). They share the policy's state encoder and configuration
(:mod:`cfjax.networks`).
"""

from __future__ import annotations

import dataclasses
import functools

import chex
from flax import linen as nn
import jax
import jax.numpy as jnp

from cfjax import networks


class _QModule(nn.Module):
  config: networks.NetworkConfig
  vocab_size: int

  @nn.compact
  def __call__(self, obs, history, history_mask, instruction, action, position):
    cfg = self.config
    s = networks.StateEncoder(cfg, self.vocab_size, name="encoder")(
      obs, history, history_mask, instruction
    )
    pos = jax.nn.one_hot(position, cfg.L, dtype=obs.dtype)
    x = jnp.concatenate([s, action, pos], axis=-1)
    qs = []
    for i in range(cfg.num_q):
      h = networks.MLP(cfg.hidden_sizes, cfg.activation, cfg.layer_norm, name=f"q{i}_trunk")(x)
      qs.append(nn.Dense(1, name=f"q{i}_out")(h)[:, 0])
    return jnp.stack(qs, axis=-1)


class _VModule(nn.Module):
  config: networks.NetworkConfig
  vocab_size: int

  @nn.compact
  def __call__(self, obs, history, history_mask, instruction):
    cfg = self.config
    s = networks.StateEncoder(cfg, self.vocab_size, name="encoder")(
      obs, history, history_mask, instruction
    )
    h = networks.MLP(cfg.hidden_sizes, cfg.activation, cfg.layer_norm, name="trunk")(s)
    return nn.Dense(1, name="out")(h)[:, 0]


@dataclasses.dataclass(frozen=True)
class QNetwork:
  """Twin Q on the decision state and one executed action.

  ``apply(params, obs [B, obs], history [B, p, A], history_mask [B, p], instruction [B, W],
  action [B, A], position [B] int) -> q [B, num_q]``; ``position`` is the step's index
  ``j`` within its chunk's plan (``0 <= j < L``; ``t - t_k`` for the step at time ``t``).
  """

  config: networks.NetworkConfig
  obs_size: int
  action_size: int
  vocab_size: int

  @functools.cached_property
  def module(self) -> nn.Module:
    return _QModule(self.config, self.vocab_size)

  def init(self, key: jax.Array):
    state = networks.dummy_state(self.obs_size, self.config.p, self.action_size)
    action, position = jnp.zeros((1, self.action_size)), jnp.zeros((1,), jnp.int32)
    return self.module.init(key, *state, action, position)

  def apply(self, params, obs, history, history_mask, instruction, action, position):
    networks.check_state(
      obs, history, history_mask, instruction, self.obs_size, self.action_size, self.config.p
    )
    chex.assert_shape(action, (obs.shape[0], self.action_size))
    chex.assert_shape(position, (obs.shape[0],))
    return self.module.apply(params, obs, history, history_mask, instruction, action, position)


@dataclasses.dataclass(frozen=True)
class VNetwork:
  """State value. ``apply(params, obs [B, obs], history [B, p, A], history_mask [B, p],
  instruction [B, W]) -> v [B]``."""

  config: networks.NetworkConfig
  obs_size: int
  action_size: int
  vocab_size: int

  @functools.cached_property
  def module(self) -> nn.Module:
    return _VModule(self.config, self.vocab_size)

  def init(self, key: jax.Array):
    return self.module.init(
      key, *networks.dummy_state(self.obs_size, self.config.p, self.action_size)
    )

  def apply(self, params, obs, history, history_mask, instruction):
    networks.check_state(
      obs, history, history_mask, instruction, self.obs_size, self.action_size, self.config.p
    )
    return self.module.apply(params, obs, history, history_mask, instruction)


@dataclasses.dataclass(frozen=True)
class Critics:
  """The critic pair. ``init(key) -> {"q": q_params, "v": v_params}``."""

  q: QNetwork
  v: VNetwork

  def init(self, key: jax.Array):
    key_q, key_v = jax.random.split(key)
    return {"q": self.q.init(key_q), "v": self.v.init(key_v)}


def make_critics(
  config: networks.NetworkConfig, obs_size: int, action_size: int, instruction_vocab
) -> Critics:
  """Builds the twin-Q and V critics (arguments as :func:`make_policy`)."""
  if not isinstance(config, networks.NetworkConfig):
    raise ValueError(f"config must be a NetworkConfig, got {type(config).__name__}")
  networks.check_size("obs_size", obs_size)
  networks.check_size("action_size", action_size)
  networks.check_normaliser(config, obs_size, action_size)
  vocab = networks.vocab_size_of(instruction_vocab)
  return Critics(
    q=QNetwork(config, obs_size, action_size, vocab),
    v=VNetwork(config, obs_size, action_size, vocab),
  )
