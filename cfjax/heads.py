"""The chunk heads, one place: ``NetworkConfig.head`` -> its policy builder, and the one way
code draws a chunk from any policy.

A head is a frozen, hashable policy object with ``config`` (a
:class:`cfjax.networks.NetworkConfig`), ``init(key)`` and ``draw(params, obs, history,
history_mask, instruction, key, temperature) -> raw chunk [B, L, A]``. The Gaussian head
(:class:`cfjax.networks.Policy`) also has ``apply -> (mean, log_std)``; the flow head
(:class:`cfjax.flow_head.FlowPolicy`) ``velocity``. A policy of one's own with only the
Gaussian ``apply`` is drawn from as a Gaussian (:func:`draw`).
"""

from __future__ import annotations

from typing import Any

from flax import struct
import jax
import jax.numpy as jnp

from cfjax import flow, flow_head, networks, normalization

BUILDERS = {"gaussian": networks.make_policy, "flow": flow_head.make_flow_policy}
assert tuple(BUILDERS) == networks.HEADS


def make_policy(config: networks.NetworkConfig, obs_size: int, action_size: int, instruction_vocab):
  """The policy of ``config.head`` (arguments as :func:`cfjax.networks.make_policy`)."""
  head = getattr(config, "head", None)
  if head not in BUILDERS:
    raise ValueError(f"NetworkConfig.head must be one of {tuple(BUILDERS)}, got {head!r}")
  return BUILDERS[head](config, obs_size, action_size, instruction_vocab)


@struct.dataclass
class ContrastParams:
  """The params a contrasting executor's draw needs (BID's forward contrast,
  :attr:`cfjax.chunking.Executor.contrasts`): ``strong``, the evaluated policy's, and ``weak``,
  a weaker policy's of the same network (its BC checkpoint, for an AWAC-tuned policy). A
  pytree, so it travels through the rollouts as any params do."""

  strong: Any
  weak: Any


def head_of(policy) -> str:
  """``"gaussian"`` or ``"flow"``: the policy's ``config.head`` (``"gaussian"`` for a policy of
  one's own whose config does not say)."""
  return getattr(getattr(policy, "config", None), "head", "gaussian")


def draw(policy, params, obs, history, history_mask, instruction, key, temperature: float):
  """A raw chunk ``[B, L, A]`` of ``policy`` at the batched decision state: its ``draw``, or
  for a policy with only ``apply -> (mean, log_std)`` :func:`cfjax.networks.draw_gaussian`.
  ``temperature`` scales the noise (0: the deterministic chunk, the Gaussian's mean)."""
  own = getattr(policy, "draw", None)
  if own is not None:
    return own(params, obs, history, history_mask, instruction, key, temperature)
  mean, log_std = policy.apply(params, obs, history, history_mask, instruction)
  return networks.draw_gaussian(mean, log_std, key, temperature)


def chunk_gaussian(policy, params, obs, history, history_mask, instruction, chunk, key):
  """The per-entry Gaussian ``(mean, log_std)`` ``[B, L, A]`` (raw units) a policy's
  likelihood terms read for the raw chunk ``chunk [B, L, A]`` at the decision state: the
  Gaussian head's own ``apply`` (``chunk`` and ``key`` unused); for a clean-output flow head
  its denoiser at ``x_t = (1 - t) ε + t z`` of the chunk's normalised ``z``, with ``ε`` and
  ``t`` (the head's training pairs', :func:`cfjax.flow_head.training_noise_and_times`) per
  chunk from ``key`` (the same key gives the same ``(ε, t)``, so two params' Gaussians are
  comparable). A velocity-output flow head has no log-std: refused."""
  if head_of(policy) != "flow":
    return policy.apply(params, obs, history, history_mask, instruction)
  net = policy.config
  if net.flow_output != "clean":
    raise ValueError(
      f"a likelihood of the flow head needs flow_output='clean', got {net.flow_output!r}"
    )
  z = policy.normalized_chunk(obs, chunk)
  key_noise, key_time = jax.random.split(key)
  noise, t = flow_head.training_noise_and_times(net, key_noise, key_time, z)
  x_t = flow.interpolate(noise, z, t)
  clean, log_std = policy.denoise(params, obs, history, history_mask, instruction, x_t, t)
  return policy.raw_chunk(obs, clean), normalization.raw_log_std(net, log_std)


def draw_for(
  executor, policy, params, obs, history, history_mask, instruction, exec_state, key, temperature
):
  """The raw chunk ``[B, L, A]`` ``executor`` receives at a query (its
  :attr:`~cfjax.chunking.Executor.proposal`): the policy's :func:`draw`; for ``rtc`` a flow
  policy's draw inpainted toward the plan (:meth:`~cfjax.flow_head.FlowPolicy.draw_guided`);
  for ``rtc_train`` its draw with the plan's d frozen steps given clean
  (:meth:`~cfjax.flow_head.FlowPolicy.draw_prefixed`; d = 0 before the first chunk); for ``bid``
  the most coherent with the plan of ``num_samples`` draws (keys folded from
  ``key``; at ``temperature`` 0 they are drawn at 1, since identical draws leave nothing to
  choose), coherence in normalised action units (:func:`cfjax.flow.bid_select`); with
  ``num_references`` K > 0 also contrasted against as many draws of the weaker policy (keys
  folded on from N): ``params`` is then a :class:`ContrastParams`.
  ``exec_state`` is the batched executor state (leading axis B)."""
  contrasts = executor.contrasts
  if contrasts != isinstance(params, ContrastParams):
    raise ValueError(
      f"executor {executor.name!r} with num_references={executor.num_references} "
      + (
        "contrasts against a weaker policy: params must be cfjax.heads.ContrastParams(strong, "
        "weak) (cfjax.evaluation.evaluate(..., weak_params=...))"
        if contrasts
        else "draws from one policy: params must be the policy's, not ContrastParams"
      )
    )
  weak = params.weak if contrasts else None
  params = params.strong if contrasts else params
  state = (params, obs, history, history_mask, instruction)
  if executor.proposal is None:
    return draw(policy, *state, key, temperature)
  target, weights = jax.vmap(executor.guide)(exec_state)  # [B, L, A], [B, L]
  if executor.proposal in ("rtc", "prefix"):
    if head_of(policy) != "flow":
      raise ValueError(
        f"executor {executor.name!r} guides a flow policy's denoising: it needs "
        f"--policy-head=flow, got the {head_of(policy)} head"
      )
    if executor.proposal == "prefix":  # the plan's frozen d steps given clean (none yet: 0)
      started = jnp.any(weights > 0, axis=-1)
      d = jnp.where(started, executor.spec.d, 0)
      return policy.draw_prefixed(*state, key, temperature, target, d)
    return policy.draw_guided(*state, key, temperature, target, weights, executor.max_guidance)
  warm = 1.0 if networks.deterministic(temperature) else temperature
  n = executor.num_samples

  def draws(p, first):  # [N, B, L, A]: the N draws batched, key first + i for draw i
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(first + jnp.arange(n))
    rest = (obs, history, history_mask, instruction)
    return jax.vmap(lambda k: draw(policy, p, *rest, k, warm))(keys)

  samples = draws(params, 0)
  net = getattr(policy, "config", None)
  if hasattr(net, "action_shift"):  # coherence per dimension in units of its spread
    units = lambda x: normalization.normalized_actions(net, x)  # noqa: E731
  else:
    units = lambda x: x  # noqa: E731
  weak_u = None if weak is None else units(draws(weak, n))
  _, index = flow.bid_select(
    units(samples), units(target), weights, weak_u, executor.num_references or 0
  )
  return jnp.take_along_axis(samples, index[None, :, None, None], axis=0)[0]
