"""Batched demonstration generation with an env's scripted expert.

:func:`generate_demos` rolls out an env's scripted expert, batched by ``vmap`` inside one jitted
``lax.scan`` over ``env.horizon`` control steps (or, with ``loop="host"``, from Python over the
env's shared jitted batched step: :func:`make_demo_rollout`), and keeps the successful episodes
(or all of them) as a :class:`cfjax.data.DemoSet`.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from typing import Any, Mapping, Optional

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cfjax import compiled
from cfjax.data.demos import DemoSet, make_demo_set
from cfjax import env_steps

__all__ = ["DEMO_LOOPS", "make_demo_rollout", "generate_demos"]

_KEEP_CHOICES = ("success", "all")

# The logger of cfjax.data (the name it had before cfjax.data became a package).
logger = logging.getLogger("cfjax.data")


def _json_default(value):
  if isinstance(value, np.generic):
    return value.item()
  if isinstance(value, np.ndarray):
    return value.tolist()
  raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _episode_keys(key, num: int):
  """Per-episode (reset, expert) keys ``[num]`` each, independent of the batch size."""
  keys = jax.random.split(key, num)
  return (
    jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys),
    jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys),
  )


def _select(alive, new, old):
  alive = jnp.reshape(alive, alive.shape + (1,) * (new.ndim - alive.ndim))
  return jnp.where(alive, new, old)


def _demo_record(state, nstate, action, alive):
  """One step's bookkeeping: the record of step t and the state frozen after done."""
  rec_obs = _select(alive, state.obs, jnp.zeros_like(state.obs))
  rec_act = _select(alive, action, jnp.zeros_like(action))
  # The tokens the action was chosen under (zero after the episode, like obs and actions).
  ins = state.info["instruction"].astype(jnp.int32)
  rec_ins = _select(alive, ins, jnp.zeros_like(ins))
  state = jax.tree.map(functools.partial(_select, alive), nstate, state)
  alive_next = alive & ~(nstate.done > 0.5)
  return state, alive_next, (rec_obs, rec_act, rec_ins, alive)


def _demo_result(final, obs, act, ins, alive):
  """Time-major records ``[T, B, ...]`` -> the rollout's result dict (batch-major)."""
  return dict(
    obs=jnp.swapaxes(obs, 0, 1),
    actions=jnp.swapaxes(act, 0, 1),
    length=jnp.sum(alive, axis=0).astype(jnp.int32),
    success=final.info["success"] > 0.5,
    instruction=jnp.swapaxes(ins, 0, 1),
    final_obs=final.obs,
  )


def make_demo_rollout(env, batch_size: int, loop: str = "scan"):
  """Returns ``rollout(reset_keys [B], expert_keys [B]) -> dict`` for ``env``.

  ``loop="scan"``: one jitted ``lax.scan`` over ``env.horizon`` control steps of
  ``B = batch_size`` envs batched by ``vmap``. ``loop="host"``: the steps run from Python
  over the env's shared jitted batched step (``cfjax.env_steps.batched_env``) and a jitted
  expert, so on CPU the env is compiled once for demos, training rollouts and evaluation
  alike. Both give the same result. An episode is recorded until ``state.done`` is set (that
  step included), after which its state is frozen. The result holds ``obs [B, T, obs]`` and
  ``actions [B, T, A]`` (zero after the episode), ``length [B] int32``, ``success [B] bool``
  from the final state, ``instruction [B, T, W]`` (the tokens each action was chosen under)
  and ``final_obs [B, obs]``.
  """
  if loop not in DEMO_LOOPS:
    raise ValueError(f"loop must be one of {DEMO_LOOPS}, got {loop!r}")
  horizon = int(env.horizon)
  expert_step = jax.vmap(env.expert)

  def expert_keys_at(expert_keys, t):
    return jax.vmap(jax.random.fold_in, (0, None))(expert_keys, t)

  if loop == "host":
    env_fns = env_steps.batched_env(env)
    expert = jax.jit(lambda state, keys, t: expert_step(state, expert_keys_at(keys, t)))
    record, result = jax.jit(_demo_record), jax.jit(_demo_result)

    def host_rollout(reset_keys, expert_keys):
      chex.assert_shape([reset_keys, expert_keys], (batch_size,) + reset_keys.shape[1:])
      state = env_fns.reset(reset_keys)
      alive = jnp.ones((batch_size,), bool)
      records = []
      for t in range(horizon):
        action = expert(state, expert_keys, jnp.asarray(t, jnp.int32))
        state, alive, rec = record(state, env_fns.step(state, action), action, alive)
        records.append(rec)
      obs, act, ins, alive_t = (jnp.stack(x) for x in zip(*records))
      return result(state, obs, act, ins, alive_t)

    return host_rollout

  def rollout(reset_keys, expert_keys):
    chex.assert_shape([reset_keys, expert_keys], (batch_size,) + reset_keys.shape[1:])
    state0 = jax.vmap(env.reset)(reset_keys)

    def body(carry, t):
      state, alive = carry  # alive [B]: the episode has not finished before step t
      action = expert_step(state, expert_keys_at(expert_keys, t))
      state, alive_next, rec = _demo_record(state, jax.vmap(env.step)(state, action), action, alive)
      return (state, alive_next), rec

    alive0 = jnp.ones((batch_size,), bool)
    (final, _), (obs, act, ins, alive) = jax.lax.scan(
      body, (state0, alive0), jnp.arange(horizon, dtype=jnp.int32)
    )
    return _demo_result(final, obs, act, ins, alive)

  return jax.jit(rollout)


DEMO_LOOPS = ("scan", "host")
_cached_demo_rollout = compiled.cached(maxsize=4)(make_demo_rollout)


def generate_demos(
  env,
  key,
  num_episodes: int,
  *,
  batch_size: int,
  keep: str = "success",
  env_name: Optional[str] = None,
  attrs: Optional[Mapping[str, Any]] = None,
  loop: str = "scan",
) -> DemoSet:
  """Rolls out ``env.expert`` for ``num_episodes`` episodes, batched, and keeps the demos.

  Episodes run in batches of ``batch_size`` through one compiled rollout (a jitted ``lax.scan``
  over ``env.horizon`` steps of vmapped ``reset``/``expert``/``step``); the last batch is padded
  and its extra episodes discarded. Episode i's keys derive from ``split(key, num_episodes)[i]``,
  so the episodes do not depend on ``batch_size``.

  Args:
    env: a brax ``Env`` with ``horizon``, ``expert(state, key) -> action [A]``, ``control_hz``
      and ``state.info["instruction"|"success"]`` (docs/interfaces.md).
    key: PRNG key.
    num_episodes: episodes to roll out (attempted), >= 1.
    batch_size: envs per batch, >= 1.
    keep: ``"success"`` keeps only successful episodes, ``"all"`` keeps every episode.
    env_name: name recorded in the set (default: ``env.name`` if present, else the class name).
    attrs: extra free-form attributes to record.
    loop: ``"scan"`` (one compiled program) or ``"host"`` (:func:`make_demo_rollout`).

  Returns:
    A numpy DemoSet of the kept episodes, ``T = env.horizon``. Its attrs record
    ``num_attempted``, ``num_kept``, ``kept_fraction``, ``success_rate``, ``keep`` and the
    generating ``seed`` (the key's data); the kept fraction is also logged at INFO level.
  """
  _check_generate_args(env, num_episodes, batch_size, keep)
  num_episodes, batch_size = int(num_episodes), int(batch_size)
  out = _roll_out_batches(env, key, num_episodes, batch_size, loop)

  success = out["success"]
  kept = success if keep == "success" else np.ones_like(success)
  num_kept = int(np.sum(kept))
  seed = np.asarray(jax.random.key_data(key)).tolist()
  info = dict(attrs or {})
  info.update(
    num_attempted=num_episodes,
    num_kept=num_kept,
    kept_fraction=num_kept / num_episodes,
    success_rate=float(np.mean(success)),
    keep=keep,
    seed=seed,
    batch_size=batch_size,
  )
  logger.info(
    "generate_demos: kept %d of %d episodes (%.1f%%; success rate %.1f%%)",
    num_kept,
    num_episodes,
    100.0 * num_kept / num_episodes,
    100.0 * float(np.mean(success)),
  )
  if num_kept == 0:
    logger.warning("generate_demos: no episode was kept (keep=%r); the set is empty", keep)
  name = env_name if env_name is not None else getattr(env, "name", type(env).__name__)
  return make_demo_set(
    obs=out["obs"][kept],
    actions=out["actions"][kept],
    instruction=out["instruction"][kept],
    length=out["length"][kept],
    success=success[kept],
    final_obs=out["final_obs"][kept],
    env_name=str(name),
    control_hz=float(getattr(env, "control_hz", 0.0)),
    attrs=json.loads(json.dumps(info, default=_json_default)),
  )


def _check_generate_args(env, num_episodes, batch_size, keep: str) -> None:
  for name, value in (("num_episodes", num_episodes), ("batch_size", batch_size)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
      raise ValueError(f"{name} must be an int >= 1, got {value!r}")
  if keep not in _KEEP_CHOICES:
    raise ValueError(f"keep must be one of {_KEEP_CHOICES}, got {keep!r}")
  for name in ("horizon", "expert", "reset", "step"):
    if not hasattr(env, name):
      raise ValueError(f"env {type(env).__name__} has no {name!r}; see docs/interfaces.md")
  horizon = env.horizon
  if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
    raise ValueError(f"env.horizon must be an int >= 1, got {horizon!r}")


def _roll_out_batches(env, key, num_episodes: int, batch_size: int, loop: str) -> dict:
  """The rollout's result dict (numpy) of ``num_episodes`` episodes, run ``batch_size`` at a
  time (the last batch padded with repeated keys and cut)."""
  try:
    hash(env)
  except TypeError:
    rollout = make_demo_rollout(env, batch_size, loop)
  else:  # reuse the compiled rollout across calls with the same env and batch size
    rollout = _cached_demo_rollout(env, batch_size, loop)
  num_batches = math.ceil(num_episodes / batch_size)
  reset_keys, expert_keys = _episode_keys(key, num_episodes)
  # Padding episodes of the last batch reuse earlier keys; they are discarded below.
  order = np.arange(num_batches * batch_size) % num_episodes
  reset_keys, expert_keys = reset_keys[order], expert_keys[order]
  parts = []
  for b in range(num_batches):
    sl = slice(b * batch_size, (b + 1) * batch_size)
    parts.append(jax.device_get(rollout(reset_keys[sl], expert_keys[sl])))
  out = {k: np.concatenate([p[k] for p in parts])[:num_episodes] for k in parts[0]}
  if out["obs"].ndim != 3 or out["actions"].ndim != 3:
    raise ValueError(
      f"env must give obs [obs] and actions [A] per env; got batched obs {out['obs'].shape} "
      f"and actions {out['actions'].shape}"
    )
  return out
