"""The jitted chunked-policy rollout (docs/design.md §1, §5).

``make_rollout`` binds the static structure (env, policy and a :class:`RolloutSpec`: executor,
horizon, sampling mode, jitter, loop structure; the history length is the policy's) and
returns a :class:`RolloutFn`, one ``jax.jit`` over the
whole batched rollout: arrays (params, keys) flow through, nothing leaves the device until the
:class:`Trajectory` is complete. ``rollout`` is a convenience that caches the compiled
function on its static arguments.

Per stream the protocol is the one of docs/interfaces.md::

  for t in range(T):
    if t % ex.query_period == 0:                  # query k = t // query_period
      chunk_k = policy(o_t, h_t, l)                # h_t: the last p executed actions
      state = ex.update(state, chunk_k)
    state, ã_t = ex.act(state)
    env_state = env.step(env_state, applied(ã_t))  # applied = ã_t unless jitter holds ã_{t-1}

The inference delay ``d`` lives in the executor (frozen zone); the rollout queries the policy
at the query times with the observation and history of that time.

Loop structure (``loop=``, :data:`LOOPS`; both give identical trajectories). ``"flat"``
(default): one ``lax.scan`` over control steps; the policy runs under ``lax.cond`` whose
predicate is the *unbatched* step counter (``vmap`` is applied inside the scan body, so the cond
stays a real branch and does not become a select that runs the policy every step); the env step
is traced once. ``"host"``: the control steps run from Python, the env's batched
``reset``/``step`` are jitted once per env and batch size and shared by every rollout over that
env (``cfjax.env_steps.batched_env``), the policy query, executor and bookkeeping are small jits
of their own. On CPU, where compiling an MJX env costs far more than dispatching its steps, this
compiles the env once for all executors, the expert and the training rollouts; it is not itself
traceable (no ``jax.jit`` around it). The loops over query periods that the benchmark profiles
(``experiments/bench_rollout.py``) are built from the public step pieces of :class:`RolloutFn`
(:meth:`~RolloutFn.init_carry`, :meth:`~RolloutFn.query`, :meth:`~RolloutFn.act_and_step`,
:meth:`~RolloutFn.trajectory`). docs/rollout.md has the profile.

Control-delay jitter (``jitter`` = j ms, the paper's ±j ms). Each control step draws a delay
``δ_t ~ U(-j, j)`` ms for the command ``ã_t``; an early command (δ <= 0) is applied at its tick
as usual; a late one (δ > 0) is not there yet for the first ``δ`` ms of the control period
``Δ = 1000 / env.control_hz`` ms, during which the actuator still holds ``ã_{t-1}``. The env
interface applies one action per control step, so the fraction is modelled stochastically: with
probability ``min(δ_t, Δ) / Δ`` the env receives ``ã_{t-1}`` for the whole step instead of
``ã_t`` (the expected applied action equals the time average over the period). Marginal hold
probability ``j / (4Δ)`` for ``j <= Δ``. Delays beyond one period are clipped to one period.
The executed stream ``ã`` (the commands, which the history and the metrics use) is unaffected;
``Trajectory.applied_actions`` records what the env received. The first step is never held.

Episodes do not auto-reset: after the step that sets ``done`` the env keeps stepping, but
those steps are marked invalid (``valid = 0``), rewards there are zeroed, and success and
``final_metrics`` are read at the last valid step.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from cfjax import chunking
from cfjax import compiled
from cfjax import env_steps
from cfjax import heads

LOOPS = ("flat", "host")


@struct.dataclass
class Trajectory:
  """A batch of rollouts. ``K = ceil(T / query_period)`` policy queries.

  Attributes:
    actions: ``[B, T, A]`` executed (post-executor) actions ``ã_t``.
    applied_actions: ``[B, T, A]`` what the env received (differs from ``actions`` only
      under jitter).
    chunks: ``[B, K, L, A]`` raw chunks (the mean, or the sample when not deterministic).
    history: ``[B, K, p, A]`` the executed-action history chunk k saw (oldest first).
    history_mask: ``[B, K, p]`` its validity (0 = zero padding before the episode start).
    rewards: ``[B, T]`` env rewards, zeroed on invalid steps.
    done: ``[B, T]`` latched done after step t.
    valid: ``[B, T]`` 1 until and including the step that set done.
    chunk_valid: ``[B, K]`` 1 where the query time ``k * query_period`` is a valid step.
    success: ``[B]`` latched success at the last valid step.
    instruction: ``[B, T, W]`` the instruction tokens each ``ã_t`` was chosen under (a
      chained env switches them mid-episode).
    final_metrics: dict of ``[B]``: ``State.metrics`` at the last valid step.
    observations: ``[B, T, obs]`` the observation each ``ã_t`` was chosen at (``o_t``), or
      None unless ``record_obs``.
    final_observation: ``[B, obs]`` ``o_T`` after the last step, or None unless ``record_obs``.
    qpos: ``[B, T, nq]`` the MJX state's ``qpos`` each ``ã_t`` was chosen at, or None unless
      ``record_qpos`` (what a video renders).
    query_period: control steps between queries (static); step t came from chunk
      ``t // query_period`` at plan position ``t % query_period``.
  """

  actions: jax.Array
  applied_actions: jax.Array
  chunks: jax.Array
  history: jax.Array
  history_mask: jax.Array
  rewards: jax.Array
  done: jax.Array
  valid: jax.Array
  chunk_valid: jax.Array
  success: jax.Array
  instruction: jax.Array
  final_metrics: dict[str, jax.Array]
  observations: jax.Array | None = None
  final_observation: jax.Array | None = None
  qpos: jax.Array | None = None
  query_period: int = struct.field(pytree_node=False, default=1)

  @property
  def num_steps(self) -> int:
    return self.actions.shape[1]

  @property
  def num_chunks(self) -> int:
    return self.chunks.shape[1]


@struct.dataclass
class _Carry:
  env_state: Any  # batched env State
  exec_state: Any  # batched ExecState
  history: jax.Array  # [B, p, A]
  history_mask: jax.Array  # [B, p]
  prev_action: jax.Array  # [B, A] executed action of the previous step
  done: jax.Array  # [B] latched
  success: jax.Array  # [B]
  final_metrics: dict


def _check_int(name, value, minimum):
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
    raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
  return int(value)


def raw_key(key, name: str = "key", batched: bool = False) -> jax.Array:
  """A PRNG key as the raw ``uint32 [2]`` array the envs take (``[B, 2]`` when ``batched``):
  typed keys (``jax.random.key``) are unwrapped; anything else is refused naming ``name``."""
  key = key if isinstance(key, jax.Array) else jnp.asarray(key)
  if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.key_data(key)
  rank = 2 if batched else 1
  shape = tuple(key.shape)
  if len(shape) != rank or shape[-1] != 2 or key.dtype != jnp.uint32:
    raise ValueError(
      f"{name} must be a PRNG key{'s' if batched else ''} (jax.random.key or "
      f"PRNGKey; raw uint32 [{'B, ' if batched else ''}2]), got "
      f"{key.dtype}{list(shape)}"
    )
  if batched and shape[0] == 0:
    raise ValueError(f"{name} must hold at least one key, got shape {shape}")
  return key


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
  """The static structure of a rollout besides its env and policy: frozen, validated and
  hashable, so that ``(env, policy, spec)`` is the compiled rollout's cache key.

  Attributes:
    executor: a ``cfjax.chunking.Executor`` (any kind); its spec gives L, O, d.
    horizon: control steps T.
    deterministic: execute the chunk mean (True) or a sample (one key per env and query).
    noise_scale: samples are ``mean + noise_scale * std * ε`` (1 = the policy's own
      distribution; smaller explores less), when not deterministic.
    record_obs: also return the observations.
    record_qpos: also return the MJX ``qpos`` of every step (for videos).
    jitter: control-delay jitter amplitude in ms (module docstring), or None.
    loop: ``"flat"`` or ``"host"`` (module docstring, :data:`LOOPS`).
  """

  executor: chunking.Executor
  horizon: int
  deterministic: bool = True
  noise_scale: float = 1.0
  record_obs: bool = False
  record_qpos: bool = False
  jitter: float | None = None
  loop: str = "flat"

  def __post_init__(self):
    if not isinstance(self.executor, chunking.Executor):
      raise ValueError(
        f"executor must come from cfjax.chunking.make_executor, got {type(self.executor).__name__}"
      )
    if self.loop not in LOOPS:
      raise ValueError(f"loop must be one of {LOOPS}, got {self.loop!r}")
    object.__setattr__(self, "horizon", _check_int("horizon", self.horizon, 1))
    noise_scale = float(self.noise_scale)
    if not noise_scale >= 0:
      raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale!r}")
    object.__setattr__(self, "noise_scale", noise_scale)
    for name in ("deterministic", "record_obs", "record_qpos"):
      object.__setattr__(self, name, bool(getattr(self, name)))
    if self.jitter is not None:
      jitter = float(self.jitter)
      if not jitter >= 0.0:
        raise ValueError(f"jitter (ms) must be >= 0 or None, got {self.jitter!r}")
      object.__setattr__(self, "jitter", jitter)


def policy_history_len(policy) -> int:
  """p, the executed-action history length the policy was built with (``policy.config.p``)."""
  p = getattr(getattr(policy, "config", None), "p", None)
  if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or p < 0:
    raise ValueError(
      "the policy must say its history length as policy.config.p (an int >= 0, as "
      f"cfjax.networks policies do), got {p!r}"
    )
  return int(p)


class RolloutFn:
  """Jitted batched rollout with static structure bound (build with :func:`make_rollout`).

  ``fn(params, key, num_envs)`` resets ``num_envs`` envs from keys split off ``key``;
  ``fn(params, key, reset_keys=reset_keys)`` resets from the given ``[B, 2]`` keys (the same
  episodes for different executors) and uses ``key`` only for sampling and jitter. Returns a
  :class:`Trajectory`. ``trace_count`` counts how often the rollout was traced.
  """

  def __init__(self, env, policy, spec: RolloutSpec):
    if not isinstance(spec, RolloutSpec):
      raise ValueError(f"spec must be a RolloutSpec, got {type(spec).__name__}")
    self.env = env
    self.policy = policy
    self.rollout_spec = spec
    self.executor = spec.executor
    self.horizon = spec.horizon
    self.history_len = policy_history_len(policy)
    self.deterministic = spec.deterministic
    self.noise_scale = spec.noise_scale
    self.record_obs = spec.record_obs
    self.record_qpos = spec.record_qpos
    self.loop = spec.loop
    if spec.jitter is not None:
      control_hz = getattr(env, "control_hz", None)
      if control_hz is None or not float(control_hz) > 0:
        raise ValueError(f"jitter needs env.control_hz > 0, got {control_hz!r}")
      self.control_period_ms = 1000.0 / float(control_hz)
    self.jitter = spec.jitter
    self.spec = spec.executor.spec
    self.query_period = spec.executor.query_period
    self.num_queries = chunking.num_queries(spec.executor, self.horizon)
    self.trace_count = 0
    self._jitted = jax.jit(self._run)

  # ------------------------------------------------------------------ public

  def __call__(self, params, key, num_envs=None, *, reset_keys=None) -> Trajectory:
    key = raw_key(key, "key")
    if reset_keys is not None:
      reset_keys = raw_key(reset_keys, "reset_keys", batched=True)
    if reset_keys is None:
      if num_envs is None:
        raise ValueError("pass num_envs or reset_keys")
      num_envs = _check_int("num_envs", num_envs, 1)
      key_reset, key = jax.random.split(key)
      reset_keys = jax.random.split(key_reset, num_envs)
    elif num_envs is not None and num_envs != reset_keys.shape[0]:
      raise ValueError(
        f"num_envs={num_envs} disagrees with reset_keys of shape {tuple(reset_keys.shape)}"
      )
    if self.loop == "host":
      return self._host(params, jnp.asarray(reset_keys), key)
    return self._jitted(params, reset_keys, key)

  def lower(self, params, reset_keys, key):
    """``jax.jit(...).lower`` of the rollout (for cost analysis / HLO dumps)."""
    if self.loop == "host":
      raise ValueError("loop='host' has no single program to lower; use 'flat'")
    return self._jitted.lower(params, reset_keys, key)

  # ------------------------------------------------------------------ step pieces
  # Public so that other loop structures (experiments/bench_rollout.py) reuse them; each is
  # traceable and batched over the envs.

  def query(self, params, carry: _Carry, t, key):
    """Queries the policy at step t (batched) and hands the chunk to the executors.

    Returns ``(carry, (chunk [B, L, A], history [B, p, A], history_mask [B, p]))``.
    """
    exec_state, outs = self._query_arrays(
      params,
      carry.exec_state,
      carry.env_state.obs,
      carry.env_state.info["instruction"],
      carry.history,
      carry.history_mask,
      t,
      key,
    )
    return carry.replace(exec_state=exec_state), outs

  def _query_arrays(self, params, exec_state, obs, instruction, history, history_mask, t, key):
    """``-> (exec_state, (chunk [B, L, A], history [B, p, A], history_mask [B, p]))``."""
    key_chunk = jax.random.fold_in(jax.random.fold_in(key, t), 0)
    temperature = 0.0 if self.deterministic else self.noise_scale
    chunk = heads.draw_for(
      self.executor,
      self.policy,
      params,
      obs,
      history,
      history_mask,
      instruction,
      exec_state,
      key_chunk,
      temperature,
    )
    B, A = obs.shape[0], self.env.action_size
    if tuple(chunk.shape) != (B, self.spec.L, A):
      raise ValueError(
        f"the policy gave a chunk of shape {tuple(chunk.shape)}; the "
        f"executor's spec needs [B={B}, L={self.spec.L}, A={A}]"
      )
    exec_state = jax.vmap(self.executor.update)(exec_state, chunk.astype(history.dtype))
    return exec_state, (chunk.astype(history.dtype), history, history_mask)

  def _act(self, carry: _Carry, t, key):
    """The executors' action for step t (batched) -> ``(exec_state, action, applied)``."""
    exec_state, action = jax.vmap(self.executor.act)(carry.exec_state)
    applied = action
    if self.jitter is not None and self.jitter > 0:
      key_jit = jax.random.fold_in(jax.random.fold_in(key, t), 1)
      key_delay, key_hold = jax.random.split(key_jit)
      B = action.shape[0]
      delay = jax.random.uniform(key_delay, (B,), minval=-self.jitter, maxval=self.jitter)
      p_hold = jnp.clip(delay, 0.0, self.control_period_ms) / self.control_period_ms
      hold = (jax.random.uniform(key_hold, (B,)) < p_hold) & (t > 0)
      applied = jnp.where(hold[:, None], carry.prev_action, action)
    return exec_state, action, applied

  def _before(self, env_state) -> dict:
    """What a step records of the state its action is chosen at: the instruction tokens, and
    the observation and ``qpos`` when asked."""
    out = {"instruction": env_state.info["instruction"]}
    if self.record_obs:
      out["observations"] = env_state.obs
    if self.record_qpos:
      out["qpos"] = env_state.pipeline_state.qpos
    return out

  def _record(self, carry: _Carry, stepped, exec_state, action, applied, before: dict):
    """Bookkeeping after the env step: latches, history, the step's outputs.

    ``stepped``: ``(reward [B], done [B], success [B], metrics)`` of the stepped env state;
    ``before`` what :meth:`_before` took of the state the action was chosen at. The returned
    carry keeps ``carry.env_state`` (the caller puts the new one in).
    """
    reward, env_done, env_success, metrics = stepped
    valid = 1.0 - carry.done
    done = jnp.maximum(carry.done, env_done.astype(carry.done.dtype))
    success = jnp.maximum(carry.success, valid * env_success.astype(carry.success.dtype))
    final_metrics = jax.tree.map(
      lambda new, old: jnp.where(
        valid.astype(bool).reshape((-1,) + (1,) * (new.ndim - 1)), new, old
      ),
      metrics,
      carry.final_metrics,
    )
    if self.history_len > 0:
      history = jnp.concatenate([carry.history[:, 1:], action[:, None]], axis=1)
      history_mask = jnp.concatenate(
        [carry.history_mask[:, 1:], jnp.ones_like(carry.history_mask[:, :1])], axis=1
      )
    else:
      history, history_mask = carry.history, carry.history_mask
    new_carry = carry.replace(
      exec_state=exec_state,
      history=history,
      history_mask=history_mask,
      prev_action=action,
      done=done,
      success=success,
      final_metrics=final_metrics,
    )
    out = {
      "actions": action,
      "applied_actions": applied,
      "rewards": reward * valid,
      "done": done,
      "valid": valid,
      **before,
    }
    return new_carry, out

  def act_and_step(self, carry: _Carry, t, key):
    """Executes one control step (batched); returns the new carry and the step's outputs."""
    exec_state, action, applied = self._act(carry, t, key)
    env_state = jax.vmap(self.env.step)(carry.env_state, applied)
    new_carry, out = self._record(
      carry,
      _stepped(env_state),
      exec_state,
      action,
      applied,
      self._before(carry.env_state),
    )
    return new_carry.replace(env_state=env_state), out

  # ------------------------------------------------------------------ loops

  def _flat(self, params, carry, key):
    K = self.num_queries
    P = self.query_period
    B = carry.prev_action.shape[0]
    p, A, L = self.history_len, carry.prev_action.shape[-1], self.spec.L
    dtype = carry.prev_action.dtype
    buffers = (
      jnp.zeros((K, B, L, A), dtype),
      jnp.zeros((K, B, p, A), dtype),
      jnp.zeros((K, B, p), carry.history_mask.dtype),
    )

    def body(state, t):
      carry, buffers = state
      k = t // P
      if P == 1:  # every step queries (temporal_ensemble): no branch needed
        carry, outs = self.query(params, carry, t, key)
      else:
        # Only the executor state and this period's record pass through the cond; the
        # [K, ...] buffers stay outside it and are written in place every step (with the
        # slot's current value on non-query steps), so no branch copies them.
        current = tuple(jax.lax.dynamic_index_in_dim(buf, k, 0, keepdims=False) for buf in buffers)
        # The env state stays outside the cond too: only what the query reads or writes.
        query = lambda ex, obs, ins, h, hm, _: self._query_arrays(  # noqa: E731
          params, ex, obs, ins, h, hm, t, key
        )
        exec_state, outs = jax.lax.cond(
          t % P == 0,
          query,
          lambda ex, obs, ins, h, hm, cur: (ex, cur),
          carry.exec_state,
          carry.env_state.obs,
          carry.env_state.info["instruction"],
          carry.history,
          carry.history_mask,
          current,
        )
        carry = carry.replace(exec_state=exec_state)
      buffers = tuple(
        jax.lax.dynamic_update_index_in_dim(buf, x, k, 0) for buf, x in zip(buffers, outs)
      )
      carry, out = self.act_and_step(carry, t, key)
      return (carry, buffers), out

    (carry, buffers), outs = jax.lax.scan(
      body, (carry, buffers), jnp.arange(self.horizon, dtype=jnp.int32)
    )
    return carry, buffers, outs

  # ------------------------------------------------------------------ whole rollout

  def init_carry(self, env_state, B: int) -> _Carry:
    """The loop state at step 0 of ``B`` envs reset to the batched ``env_state``."""
    A = self.env.action_size
    p = self.history_len
    dtype = env_state.obs.dtype
    return _Carry(
      env_state=env_state,
      exec_state=jax.vmap(lambda _: self.executor.init(A, dtype))(jnp.arange(B)),
      history=jnp.zeros((B, p, A), dtype),
      history_mask=jnp.zeros((B, p), dtype),
      prev_action=jnp.zeros((B, A), dtype),
      done=jnp.zeros((B,), dtype),
      success=jnp.asarray(env_state.info["success"], dtype),
      final_metrics=jax.tree.map(jnp.asarray, env_state.metrics),
    )

  def trajectory(self, carry, queries, outs, final_obs) -> Trajectory:
    """Assembles the Trajectory from time-major ``[K, B, ...]`` / ``[T, B, ...]`` records.

    ``queries``: the stacked outputs of :meth:`query`; ``outs``: of :meth:`act_and_step`;
    ``final_obs [B, obs]`` the observation after the last step.
    """
    chunks, hist, hmask = queries
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [T, B, ...] -> [B, T, ...]
    outs = jax.tree.map(swap, outs)
    valid = outs["valid"]
    return Trajectory(
      actions=outs["actions"],
      applied_actions=outs["applied_actions"],
      chunks=swap(chunks),
      history=swap(hist),
      history_mask=swap(hmask),
      rewards=outs["rewards"],
      done=outs["done"],
      valid=valid,
      chunk_valid=valid[:, :: self.query_period],
      success=carry.success,
      instruction=outs["instruction"],
      final_metrics=carry.final_metrics,
      observations=outs.get("observations"),
      final_observation=final_obs if self.record_obs else None,
      qpos=outs.get("qpos"),
      query_period=self.query_period,
    )

  def _run(self, params, reset_keys, key) -> Trajectory:
    self.trace_count += 1
    chex.assert_rank(reset_keys, 2)
    env_state = jax.vmap(self.env.reset)(reset_keys)
    carry = self.init_carry(env_state, reset_keys.shape[0])
    carry, queries, outs = self._flat(params, carry, key)
    return self.trajectory(carry, queries, outs, carry.env_state.obs)

  # ------------------------------------------------------------------ host loop

  @functools.cached_property
  def _host_pieces(self):
    """Jitted agent-side pieces of the host loop (the env's own are shared, per env)."""

    def init(env_state):
      self.trace_count += 1
      return self.init_carry(env_state, env_state.obs.shape[0]).replace(env_state=None)

    def query(params, carry, obs, instruction, t, key):
      exec_state, outs = self._query_arrays(
        params, carry.exec_state, obs, instruction, carry.history, carry.history_mask, t, key
      )
      return carry.replace(exec_state=exec_state), outs

    return (
      jax.jit(init),
      jax.jit(query),
      jax.jit(self._act),
      jax.jit(self._record),
      jax.jit(self._before),
    )

  def _host(self, params, reset_keys, key) -> Trajectory:
    """``loop="host"``: the control steps run from Python; each piece is its own jit.

    The batched env ``reset``/``step`` are compiled once per env and batch size and shared
    by every rollout, executor and policy over that env (``env_steps.batched_env``), so
    evaluating several executors compiles the env once; the per-step dispatch is small against
    an MJX step on CPU (docs/rollout.md). Same trajectories as the jitted loop.
    """
    chex.assert_rank(reset_keys, 2)
    env_fns = env_steps.batched_env(self.env)
    init, query, act, record, before = self._host_pieces
    env_state = env_fns.reset(reset_keys)
    carry = init(env_state)
    queries, outs = [], []
    for t in range(self.horizon):
      t_arr = jnp.asarray(t, jnp.int32)
      if t % self.query_period == 0:
        carry, q = query(params, carry, env_state.obs, env_state.info["instruction"], t_arr, key)
        queries.append(q)
      exec_state, action, applied = act(carry, t_arr, key)
      seen = before(env_state)
      env_state = env_fns.step(env_state, applied)
      carry, out = record(carry, _stepped(env_state), exec_state, action, applied, seen)
      outs.append(out)
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    return self.trajectory(
      carry,
      jax.tree.map(stack, *queries),
      jax.tree.map(stack, *outs),
      env_state.obs,
    )


def _stepped(env_state):
  """What the bookkeeping reads of a stepped (batched) env state."""
  return (env_state.reward, env_state.done, env_state.info["success"], env_state.metrics)


def make_rollout(env, policy, executor, *, horizon: int, **options) -> RolloutFn:
  """Builds the jitted batched rollout.

  Args:
    env: unbatched Brax-style env (``reset``, ``step``, ``action_size``; ``State.info`` with
      ``instruction [W]`` and ``success []``; ``control_hz`` when ``jitter`` is used).
    policy: object with ``config.p`` (its history length) and ``apply(params, obs [B, obs],
      history [B, p, A], history_mask [B, p], instruction [B, W]) -> (mean [B, L, A],
      log_std [B, L, A])`` (``cfjax.networks``).
    executor: a ``cfjax.chunking.Executor``.
    horizon: control steps T.
    **options: the other fields of :class:`RolloutSpec` (``deterministic``, ``noise_scale``,
      ``record_obs``, ``record_qpos``, ``jitter``, ``loop``).

  Returns:
    A :class:`RolloutFn`: ``fn(params, key, num_envs)`` or ``fn(params, key,
    reset_keys=[B, 2])`` -> :class:`Trajectory`.
  """
  return RolloutFn(env, policy, RolloutSpec(executor=executor, horizon=horizon, **options))


_CACHE = compiled.Cache("rollouts.rollout", 32)


def rollout(
  env,
  policy,
  params,
  key,
  *,
  executor,
  num_envs: int | None = None,
  horizon: int | None = None,
  reset_keys=None,
  **options,
) -> Trajectory:
  """One-call rollout; caches the compiled :class:`RolloutFn` on ``(env, policy,
  RolloutSpec)``.

  ``horizon`` defaults to ``env.horizon``; ``options`` are the other fields of
  :class:`RolloutSpec`; the rest as :meth:`RolloutFn.__call__`.
  """
  if horizon is None:
    horizon = getattr(env, "horizon", None)
    if horizon is None:
      raise ValueError("horizon is required when the env has no .horizon")
  spec = RolloutSpec(executor=executor, horizon=horizon, **options)
  fn = _CACHE.get((env, policy, spec), lambda: RolloutFn(env, policy, spec))
  return fn(params, key, num_envs, reset_keys=reset_keys)


def clear_cache() -> None:
  """Drops the compiled functions cached by :func:`rollout` and
  :func:`cfjax.env_steps.batched_env`."""
  _CACHE.clear()
  env_steps._ENV_CACHE.clear()  # pylint: disable=protected-access


__all__ = [
  "Trajectory",
  "RolloutFn",
  "RolloutSpec",
  "policy_history_len",
  "make_rollout",
  "rollout",
  "clear_cache",
  "LOOPS",
]
