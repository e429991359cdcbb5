"""An env stepped from Python and raw env stepping: the batched ``reset``/``step`` programs
every host loop shares (cached per env), and the raw-stepping baseline of the benchmarks.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp

from cfjax import compiled


class BatchedEnv(NamedTuple):
  """Jitted batched ``reset(keys [B, 2])`` and ``step(state, action [B, A])`` of one env.

  ``reset`` commits its keys to the device they are on before calling ``reset_jit``: a jit
  compiles one program per placement of its inputs (committed or not), and a committed input
  commits every output, so every ``step`` then sees committed states and actions whether the
  caller's params were restored (committed) or freshly made (not). The step is then one
  program, and one persistent-cache entry, in every process.
  """

  reset_jit: Callable
  step: Callable

  def reset(self, keys) -> Any:
    keys = jnp.asarray(keys)
    return self.reset_jit(keys if keys.committed else jax.device_put(keys, keys.sharding))


_CACHE_SIZE = 32
_ENV_CACHE = compiled.Cache("env_steps.batched_env", _CACHE_SIZE)


def batched_env(env) -> BatchedEnv:
  """The env's jitted, vmapped ``reset`` and ``step``, cached per env (hashable envs by value).

  Everything that steps an env from Python (``loop="host"`` rollouts, host-loop demo
  generation) goes through these, so an env is compiled once per batch size per process.
  """
  return _ENV_CACHE.get((env,), lambda: BatchedEnv(jax.jit(jax.vmap(env.reset)), _host_step(env)))


def _host_step(env) -> Callable:
  """The batched step a Python loop calls: ``jit(vmap(env.step))``, or for an env whose physics
  runs on the host (``physics="mujoco"``: ``env.host_step()``) two jitted halves around the
  host physics, which JAX's persistent compilation cache keeps (it skips programs with host
  callbacks, so each process would compile the callback step again)."""
  host_step = getattr(env, "host_step", None)
  step = host_step() if host_step is not None else None
  return step if step is not None else jax.jit(jax.vmap(env.step))


def raw_env_rollout(env, horizon: int):
  """Jitted baseline: raw env stepping with a fixed action sequence in one flat scan.

  Returns ``fn(reset_keys [B, 2], actions [T, B, A]) -> rewards [T, B]`` (the benchmark's
  reference for what the env alone costs at the same batch size).
  """
  if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
    raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")

  @jax.jit
  def run(reset_keys, actions):
    chex.assert_rank([reset_keys, actions], [2, 3])
    chex.assert_shape(actions, (horizon, reset_keys.shape[0], env.action_size))
    state = jax.vmap(env.reset)(reset_keys)

    def body(state, action):
      state = jax.vmap(env.step)(state, action)
      return state, state.reward

    _, rewards = jax.lax.scan(body, state, actions)
    return rewards

  return run
