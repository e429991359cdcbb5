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

from cfjax import flow_head, networks

BUILDERS = {"gaussian": networks.make_policy, "flow": flow_head.make_flow_policy}
assert tuple(BUILDERS) == networks.HEADS


def make_policy(config: networks.NetworkConfig, obs_size: int, action_size: int, instruction_vocab):
  """The policy of ``config.head`` (arguments as :func:`cfjax.networks.make_policy`)."""
  head = getattr(config, "head", None)
  if head not in BUILDERS:
    raise ValueError(f"NetworkConfig.head must be one of {tuple(BUILDERS)}, got {head!r}")
  return BUILDERS[head](config, obs_size, action_size, instruction_vocab)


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
