"""The fixed normalisers a network config stores, and the maps in and out of their units
(docs/design.md §2).

``cfg`` is a :class:`cfjax.networks.NetworkConfig` (its ``obs_shift/obs_scale``,
``action_shift/action_scale``, ``residual_obs_index``, ``obs_clip`` and ``normalize_history``).
The normalisers come from the demonstrations (:func:`obs_normalizer`, :func:`action_normalizer`);
the policy's outputs are mapped out of the normalised action units (:func:`raw_actions`,
:func:`raw_log_std`, :func:`residual_offset`) and the losses map chunks back in
(:func:`normalized_actions`, :func:`normalized_log_std`); the history is read and corrupted in
the chunk targets' normalised coordinates (:func:`normalized_history`, :func:`raw_history`).
Every map is the identity without a normaliser.
"""

from __future__ import annotations

from cfjax import _platform  # noqa: F401  (XLA flags before jax)

import jax
import jax.numpy as jnp
import numpy as np


def normalized_obs(cfg, obs: jax.Array) -> jax.Array:
  """``clip((obs - obs_shift) / obs_scale, ±obs_clip)`` (identity without a normaliser)."""
  if not cfg.obs_shift:
    return obs
  z = (obs - jnp.asarray(cfg.obs_shift, obs.dtype)) / jnp.asarray(cfg.obs_scale, obs.dtype)
  return jnp.clip(z, -cfg.obs_clip, cfg.obs_clip)


def normalized_actions(cfg, actions: jax.Array) -> jax.Array:
  """Actions ``[..., A]`` in the policy's normalised action units, ``(a - shift) / scale`` per
  dimension (identity without an action normaliser).

  The supervised and AWAC losses are computed on chunks mapped by this (docs/design.md §2):
  every term is a difference of two actions (prediction and target, neighbouring steps, two
  chunks' predictions of one step), so the shift (and the residual offset) cancels and each
  dimension counts in units of its own demonstration spread.
  """
  if not cfg.action_shift:
    return actions
  shift = jnp.asarray(cfg.action_shift, actions.dtype)
  return (actions - shift) / jnp.asarray(cfg.action_scale, actions.dtype)


def normalized_log_std(cfg, log_std: jax.Array) -> jax.Array:
  """The log-std ``[..., A]`` of :func:`normalized_actions`' units: ``log σ - log scale``."""
  if not cfg.action_shift:
    return log_std
  return log_std - jnp.log(jnp.asarray(cfg.action_scale, log_std.dtype))


def residual_offset(cfg, obs: jax.Array) -> jax.Array:
  """The residual offset of each action dimension, ``obs[:, index[a]]`` (0 where ``index[a]
  = -1``), as ``[B, 1, A]`` for chunks and histories ``[B, T, A]``; a scalar 0 without
  ``residual_obs_index``. ``obs [B, O]``, raw."""
  if not cfg.residual_obs_index:
    return jnp.zeros((), obs.dtype)
  index = jnp.asarray(cfg.residual_obs_index)
  return jnp.where(index >= 0, obs[:, jnp.maximum(index, 0)], 0.0)[:, None, :]


def raw_actions(cfg, z: jax.Array) -> jax.Array:
  """The inverse of :func:`normalized_actions`: ``shift + scale * z`` per dimension."""
  if not cfg.action_shift:
    return z
  return jnp.asarray(cfg.action_shift, z.dtype) + jnp.asarray(cfg.action_scale, z.dtype) * z


def raw_log_std(cfg, log_std: jax.Array) -> jax.Array:
  """The inverse of :func:`normalized_log_std`: ``log σ + log scale``."""
  if not cfg.action_shift:
    return log_std
  return log_std + jnp.log(jnp.asarray(cfg.action_scale, log_std.dtype))


def normalized_history(cfg, obs: jax.Array, history: jax.Array) -> jax.Array:
  """Executed actions ``history [B, p, A]`` in the chunk targets' normalised coordinates:
  relative to the current residual offset (:func:`residual_offset` of ``obs [B, O]``), then
  ``(h - shift) / scale``. Identity without an action normaliser. Inverse:
  :func:`raw_history`."""
  if not cfg.action_shift:
    return history
  return normalized_actions(cfg, history - residual_offset(cfg, obs))


def raw_history(cfg, obs: jax.Array, z: jax.Array) -> jax.Array:
  """The inverse of :func:`normalized_history`: ``[B, p, A]`` normalised -> raw actions."""
  if not cfg.action_shift:
    return z
  return raw_actions(cfg, z) + residual_offset(cfg, obs)


def history_input(cfg, obs: jax.Array, history: jax.Array) -> jax.Array:
  """What the networks read of the history (see ``NetworkConfig.normalize_history``)."""
  return normalized_history(cfg, obs, history) if cfg.normalize_history else history


def obs_normalizer(obs, mask=None, *, min_scale: float = 1e-2) -> dict[str, tuple[float, ...]]:
  """Per-entry normalisation of observations ``obs [..., obs]`` (``mask [...]`` selects the
  valid ones): ``{"obs_shift": mean, "obs_scale": max(std, min_scale)}``, as tuples for
  ``NetworkConfig(**...)``. ``min_scale`` keeps constant entries (fixed fixture poses, say)
  from being blown up."""
  return _normalizer("obs", obs, mask, min_scale)


def action_normalizer(
  actions, mask=None, *, min_scale: float = 1e-2
) -> dict[str, tuple[float, ...]]:
  """As :func:`obs_normalizer` for the policy's targets ``actions [..., A]``:
  ``{"action_shift", "action_scale"}``. With ``residual_obs_index``, pass the targets
  relative to their observed offsets."""
  return _normalizer("action", actions, mask, min_scale)


def _normalizer(kind: str, x, mask, min_scale: float) -> dict[str, tuple[float, ...]]:
  obs = np.asarray(x, np.float64)
  if obs.ndim < 1 or obs.shape[-1] < 1:
    raise ValueError(f"{kind} must be [..., size] with size >= 1, got shape {obs.shape}")
  flat = obs.reshape(-1, obs.shape[-1])
  if mask is not None:
    mask = np.asarray(mask, bool)
    if mask.shape != obs.shape[:-1]:
      raise ValueError(
        f"mask must have shape {obs.shape[:-1]} ({kind} without its last axis), got {mask.shape}"
      )
    flat = flat[mask.reshape(-1)]
  if flat.shape[0] == 0 or not np.all(np.isfinite(flat)):
    raise ValueError(f"{kind}_normalizer needs at least one valid, finite entry")
  if not min_scale > 0:
    raise ValueError(f"min_scale must be > 0, got {min_scale!r}")
  scale = np.maximum(flat.std(0), min_scale)
  return {f"{kind}_shift": tuple(flat.mean(0).tolist()), f"{kind}_scale": tuple(scale.tolist())}
