"""The AWAC stage's data: episodes of executed actions, a ring buffer of online episodes, and
the samplers of critic transitions and actor chunk windows (docs/design.md §3).

Data are *episodes* of executed (post-blend) actions: the demonstrations
(:func:`episodes_from_demos`), and a ring buffer (:class:`Replay`) of the current policy's
batched rollouts with the blending executor (:func:`episodes_from_trajectory`). Both use one
layout, :class:`Episodes`, so every sampler below serves both.

Decision state of step t: ``s_t = (o_t, h̃_k, l)`` where ``k = t // S`` is the chunk that
produced ``ã_t`` and ``h̃_k = (ã_{t_k-p}, ..., ã_{t_k-1})`` its executed history
(:func:`chunk_history`, zero-padded before the episode start). The history is recomputed from
the stored executed actions, so it is exactly what the rollout handed the policy (rollouts
query at multiples of S; demonstration steps are grouped into chunks the same way).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cfjax.chunking import ChunkSpec
from cfjax.data.demos import DemoSet
from cfjax.data.pairs import ChunkPairBatch, slice_chunk_pair

__all__ = [
  "Episodes",
  "Replay",
  "episodes_from_demos",
  "episodes_from_trajectory",
  "init_replay",
  "add_episodes",
  "chunk_history",
  "Transitions",
  "sample_transitions",
  "sample_chunk_windows",
  "window_transitions",
]


@struct.dataclass
class Episodes:
  """Episodes of executed actions, padded to T steps.

  Attributes:
    obs: ``[N, T + 1, obs]`` ``o_0 .. o_T`` (``o_{t+1}`` follows ``ã_t``), zero past the end.
    actions: ``[N, T, A]`` executed actions.
    rewards: ``[N, T]``.
    terminal: ``[N, T]`` 1 on the step whose successor is terminal (success latched).
    length: ``[N] int32`` valid steps.
    instruction: ``[N, T, W] int32`` the tokens in force at each step (zero past the end).
  """

  obs: jax.Array
  actions: jax.Array
  rewards: jax.Array
  terminal: jax.Array
  length: jax.Array
  instruction: jax.Array

  @property
  def capacity(self) -> int:
    return int(self.actions.shape[0])


@struct.dataclass
class Replay:
  """A ring buffer of online episodes: ``episodes`` with ``count`` filled, next slot ``cursor``."""

  episodes: Episodes
  count: jax.Array
  cursor: jax.Array


def episodes_from_demos(demos: DemoSet) -> Episodes:
  """Demonstrations as :class:`Episodes` (reward 1 and terminal on a successful last step)."""
  demos = demos.as_numpy()
  num, steps = demos.actions.shape[:2]
  if demos.final_obs is None:
    raise ValueError(
      "episodes_from_demos needs demos with final_obs (o_T after the last "
      "action); generate them with cfjax.data.generate_demos"
    )
  obs = np.concatenate([demos.obs, np.zeros_like(demos.obs[:, :1])], axis=1)
  obs[np.arange(num), demos.length] = demos.final_obs
  last = np.arange(steps)[None] == (demos.length[:, None] - 1)
  rewards = (last & demos.success[:, None]).astype(np.float32)
  return Episodes(
    obs=jnp.asarray(obs),
    actions=jnp.asarray(demos.actions),
    rewards=jnp.asarray(rewards),
    terminal=jnp.asarray(rewards),
    length=jnp.asarray(demos.length, jnp.int32),
    instruction=jnp.asarray(demos.instruction, jnp.int32),
  )


def episodes_from_trajectory(traj) -> Episodes:
  """A rollout :class:`cfjax.rollouts.Trajectory` (with observations) as :class:`Episodes`.

  Invalid steps (after done) are zeroed; the terminal flag is the step's reward (the env's
  sparse success reward marks the step that latched success).
  """
  if traj.observations is None or traj.final_observation is None:
    raise ValueError("episodes_from_trajectory needs a rollout made with record_obs=True")
  valid = traj.valid.astype(jnp.float32)
  length = jnp.sum(valid, axis=1).astype(jnp.int32)
  steps = traj.actions.shape[1]
  obs = jnp.concatenate([traj.observations, traj.final_observation[:, None]], axis=1)
  # o_{length} is the observation after the last valid action.
  idx = jnp.minimum(length, steps - 1)
  after_last = jnp.take_along_axis(traj.observations, idx[:, None, None], axis=1)[:, 0]
  after_last = jnp.where((length == steps)[:, None], traj.final_observation, after_last)
  obs_valid = (jnp.arange(steps + 1)[None] < length[:, None]).astype(obs.dtype)
  obs = obs * obs_valid[..., None]
  obs = obs.at[jnp.arange(obs.shape[0]), length].set(after_last)
  rewards = traj.rewards * valid
  return Episodes(
    obs=obs,
    actions=traj.actions * valid[..., None],
    rewards=rewards,
    terminal=(rewards > 0).astype(jnp.float32),
    length=length,
    instruction=(traj.instruction * valid[..., None].astype(traj.instruction.dtype)).astype(
      jnp.int32
    ),
  )


def init_replay(capacity: int, like: Episodes) -> Replay:
  """An empty ring buffer of ``capacity`` episodes shaped like ``like``."""
  if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
    raise ValueError(f"replay capacity must be an int >= 1, got {capacity!r}")
  empty = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), like)
  return Replay(episodes=empty, count=jnp.zeros((), jnp.int32), cursor=jnp.zeros((), jnp.int32))


@jax.jit
def add_episodes(replay: Replay, new: Episodes) -> Replay:
  """Writes ``new`` into the ring at the cursor (oldest overwritten first)."""
  capacity = replay.episodes.capacity
  num = new.capacity
  if num > capacity:
    raise ValueError(f"cannot add {num} episodes to a replay of capacity {capacity}")
  idx = (replay.cursor + jnp.arange(num)) % capacity
  episodes = jax.tree_util.tree_map(lambda buf, x: buf.at[idx].set(x), replay.episodes, new)
  return Replay(
    episodes=episodes,
    count=jnp.minimum(replay.count + num, capacity),
    cursor=(replay.cursor + num) % capacity,
  )


def chunk_history(actions: jax.Array, t_k: jax.Array, p: int):
  """``h̃_k`` of one episode: ``(ã_{t_k-p}, ..., ã_{t_k-1})`` ``[p, A]`` and its mask ``[p]``."""
  times = t_k - p + jnp.arange(p)
  valid = times >= 0
  hist = actions[jnp.clip(times, 0, actions.shape[0] - 1)] * valid[:, None]
  return hist, valid.astype(jnp.float32)


@struct.dataclass
class Transitions:
  """Critic batch: decision states ``s_t``, ``s_{t+1}`` and what links them (leading axis B)."""

  obs: jax.Array
  history: jax.Array
  history_mask: jax.Array
  position: jax.Array
  action: jax.Array
  reward: jax.Array
  terminal: jax.Array
  next_obs: jax.Array
  next_history: jax.Array
  next_history_mask: jax.Array
  instruction: jax.Array  # [B, W] in force at t
  next_instruction: jax.Array  # [B, W] at t + 1 (the last valid step's past the end)
  mask: jax.Array


def _transition(ep: Episodes, n, t, spec: ChunkSpec, p: int) -> Transitions:
  actions = ep.actions[n]
  t_k = (t // spec.S) * spec.S
  t_next = t + 1
  hist, hmask = chunk_history(actions, t_k, p)
  next_hist, next_hmask = chunk_history(actions, (t_next // spec.S) * spec.S, p)
  return Transitions(
    obs=ep.obs[n, t],
    history=hist,
    history_mask=hmask,
    position=(t - t_k).astype(jnp.int32),
    action=actions[t],
    reward=ep.rewards[n, t],
    terminal=ep.terminal[n, t],
    next_obs=ep.obs[n, t_next],
    next_history=next_hist,
    next_history_mask=next_hmask,
    instruction=ep.instruction[n, t],
    next_instruction=ep.instruction[n, jnp.clip(jnp.minimum(t_next, ep.length[n] - 1), 0)],
    mask=(t < ep.length[n]).astype(jnp.float32),
  )


def _sample_steps(key, length: jax.Array, count, batch_size: int, stride: int, first: int):
  """Uniform (episode, t) with ``t = first + stride * i < length`` among the first ``count``."""
  num_choices = jnp.maximum((length - first + stride - 1) // stride, 0)  # [N]
  num_choices = jnp.where(jnp.arange(length.shape[0]) < count, num_choices, 0)
  cum = jnp.cumsum(num_choices)
  total = cum[-1]
  u = jax.random.randint(key, (batch_size,), 0, jnp.maximum(total, 1))
  n = jnp.clip(jnp.searchsorted(cum, u, side="right"), 0, length.shape[0] - 1)
  i = u - (cum[n] - num_choices[n])
  valid = total > 0
  return n.astype(jnp.int32), (first + stride * i).astype(jnp.int32), valid


def sample_transitions(
  key, ep: Episodes, count, batch_size: int, spec: ChunkSpec, p: int
) -> Transitions:
  """``batch_size`` transitions uniform over the valid steps of the first ``count`` episodes."""
  n, t, valid = _sample_steps(key, ep.length, count, batch_size, 1, 0)
  tr = jax.vmap(_transition, (None, 0, 0, None, None))(ep, n, t, spec, p)
  return tr.replace(mask=tr.mask * valid)


def sample_chunk_windows(
  key, ep: Episodes, count, batch_size: int, spec: ChunkSpec, p: int
) -> tuple[ChunkPairBatch, Transitions]:
  """Window pairs ``(t_k - S, t_k)`` at query times ``t_k = k S``, ``k >= 1``.

  Targets are the executed actions ``ã_{t_k..t_k+L-1}``; histories the executed ``h̃``.

  Returns:
    ``(batch, steps)``: the :class:`cfjax.data.ChunkPairBatch` and the :class:`Transitions`
    ``[B, L]`` of the steps ``t_k + j`` of window k, each at its *own* decision state: the
    observation ``o_{t_k+j}``, the history of the chunk that committed it (``t_{k'} =
    S floor((t_k + j) / S)``) and its position ``(t_k + j) - t_{k'} < S`` there. Those are the
    inputs :func:`cfjax.awac.critic_loss` trains Q and V on, so the actor's advantages are read
    where the critics were fitted (docs/design.md §3), never at positions ``>= S`` the critics never
    see.
  """
  n, t, valid = _sample_steps(key, ep.length, count, batch_size, spec.S, spec.S)
  as_demos = DemoSet(
    obs=ep.obs[:, :-1],
    actions=ep.actions,
    instruction=ep.instruction,
    length=ep.length,
    success=None,
  )
  batch = jax.vmap(slice_chunk_pair, (None, 0, 0, None, None))(as_demos, n, t, spec, p)
  batch = batch.replace(
    history_mask=batch.history_mask * valid, target_mask=batch.target_mask * valid
  )
  steps = jax.vmap(window_transitions, (None, 0, 0, None, None))(ep, n, t, spec, p)
  return batch, steps.replace(mask=steps.mask * valid)


def window_transitions(ep: Episodes, n, t_k, spec: ChunkSpec, p: int) -> Transitions:
  """The :class:`Transitions` ``[L]`` of steps ``t_k .. t_k + L - 1`` of episode ``n`` (each
  with its own decision state and in-chunk position; ``mask`` 0 past the episode end)."""
  times = t_k + jnp.arange(spec.L, dtype=jnp.int32)
  return jax.vmap(_transition, (None, None, 0, None, None))(ep, n, times, spec, p)
