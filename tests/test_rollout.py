"""Tests for cfjax.rollouts: the jitted rollout against a plain Python replay.

The toy env's observation does not depend on the action ([t, phase, sin(3 phase + t/2)]), and
the toy "policy" is a closed-form function of the observation, the history and the
instruction, so a plain Python loop (eager env, jitted executor calls, numpy policy) replays
exactly what the rollout must produce.
"""

from typing import Any
import dataclasses
import types

import cfjax  # noqa: F401  (XLA flags before jax)

import chex
from flax import struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import chunking
from cfjax import rollouts
from cfjax import env_steps
from experiments import bench_rollout

T, B, P_HIST, A = 11, 3, 3, 2


@struct.dataclass
class ToyState:
  pipeline_state: Any
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict


class ToyEnv:
  """Brax-style env; obs independent of the action; done at a random ``stop_at`` or horizon."""

  observation_size = 3
  action_size = A
  control_hz = 10.0
  instruction_length = 2

  def __init__(self, horizon=T):
    self.horizon = horizon

  @staticmethod
  def _obs(t, phase):
    t = jnp.asarray(t, jnp.float32)
    return jnp.stack([t, phase, jnp.sin(3.0 * phase + 0.5 * t)])

  def reset(self, rng):
    key_phase, key_stop = jax.random.split(rng)
    phase = jax.random.uniform(key_phase)
    stop_at = jax.random.randint(key_stop, (), 4, 2 * self.horizon)
    info = {
      "instruction": jnp.stack([1 + (phase > 0.5).astype(jnp.int32), jnp.int32(0)]),
      "success": jnp.zeros(()),
      "step": jnp.zeros((), jnp.int32),
      "stop_at": stop_at,
      "phase": phase,
    }
    metrics = {"action_sum": jnp.zeros(()), "t": jnp.zeros(())}
    return ToyState(
      pipeline_state=jnp.zeros((A,)),
      obs=self._obs(0, phase),
      reward=jnp.zeros(()),
      done=jnp.zeros(()),
      metrics=metrics,
      info=info,
    )

  def step(self, state, action):
    t = state.info["step"] + 1
    reached = (t >= state.info["stop_at"]).astype(jnp.float32)
    cum = state.pipeline_state + action
    info = dict(state.info, step=t, success=jnp.maximum(state.info["success"], reached))
    done = jnp.maximum(reached, (t >= self.horizon).astype(jnp.float32))
    metrics = {"action_sum": cum.sum(), "t": t.astype(jnp.float32)}
    return ToyState(
      pipeline_state=cum,
      obs=self._obs(t, info["phase"]),
      reward=reached * (1.0 - state.info["success"]),
      done=done,
      metrics=metrics,
      info=info,
    )


def toy_chunk_np(obs, hist, hmask, instr, L, scale, seamy):
  """``[L, A]``; ``seamy=False``: a function of absolute time only (overlaps agree)."""
  t, phase = float(obs[0]), float(obs[1])
  j = np.arange(L)[:, None]
  a = np.arange(A)[None, :]
  c = scale * np.sin(0.3 * (t + j) + a + phase)
  if seamy:
    c = (
      c
      + 0.5 * np.cos(1.7 * t + 0.9 * j + a)
      + 0.1 * np.sum(hist * hmask[:, None])
      + 0.05 * float(instr[0])
    )
  return c


@dataclasses.dataclass(frozen=True)
class ToyPolicy:
  """Batched JAX twin of :func:`toy_chunk_np`; ``params = {"scale": []}``; history length
  ``config.p``."""

  L: int
  seamy: bool = True
  log_std: float = -1.0
  p: int = P_HIST

  @property
  def config(self):
    return types.SimpleNamespace(p=self.p)

  def apply(self, params, obs, history, history_mask, instruction):
    chex.assert_rank([obs, history, history_mask, instruction], [2, 3, 2, 2])
    t, phase = obs[:, 0, None, None], obs[:, 1, None, None]
    j = jnp.arange(self.L)[None, :, None]
    a = jnp.arange(A)[None, None, :]
    c = params["scale"] * jnp.sin(0.3 * (t + j) + a + phase)
    if self.seamy:
      hsum = jnp.sum(history * history_mask[..., None], axis=(1, 2))[:, None, None]
      c = (
        c
        + 0.5 * jnp.cos(1.7 * t + 0.9 * j + a)
        + 0.1 * hsum
        + 0.05 * instruction[:, 0, None, None].astype(c.dtype)
      )
    return c, jnp.full_like(c, self.log_std)


def python_replay(env, executor, reset_key, params, p, seamy=True):
  """Plain Python loop of the protocol for one stream (docs/interfaces.md)."""
  update, act = jax.jit(executor.update), jax.jit(executor.act)
  state = env.reset(reset_key)
  ex_state = executor.init(A)
  executed, chunks, hists, masks = [], [], [], []
  for t in range(T):
    if t % executor.query_period == 0:
      past = executed[-p:] if p else []
      hist = np.zeros((p, A), np.float32)
      mask = np.zeros((p,), np.float32)
      if past:
        hist[p - len(past) :] = np.stack(past)
        mask[p - len(past) :] = 1.0
      chunk = toy_chunk_np(
        np.asarray(state.obs),
        hist,
        mask,
        np.asarray(state.info["instruction"]),
        executor.spec.L,
        float(params["scale"]),
        seamy,
      )
      chunks.append(chunk)
      hists.append(hist)
      masks.append(mask)
      ex_state = update(ex_state, jnp.asarray(chunk, jnp.float32))
    ex_state, action = act(ex_state)
    executed.append(np.asarray(action))
    state = env.step(state, action)
  return np.stack(executed), np.stack(chunks), np.stack(hists), np.stack(masks)


SPEC_D0 = chunking.ChunkSpec(L=5, O=3, d=0)
SPEC_D1 = chunking.ChunkSpec(L=5, O=3, d=1)
SPEC_O0 = chunking.ChunkSpec(L=3, O=0, d=0)
CASES = [
  ("none", SPEC_O0, {}),
  ("latest", SPEC_D0, {}),
  ("latest", SPEC_D1, {}),
  ("blend", SPEC_D0, {}),
  ("blend", SPEC_D1, {}),
  ("blend", SPEC_D1, {"blend_against": "plan"}),
  ("temporal_ensemble", SPEC_D0, {}),
  ("temporal_ensemble", SPEC_D1, {}),
  ("ema", SPEC_D0, {}),
  ("ema", SPEC_D1, {}),
  ("blend_ema", SPEC_D0, {}),
  ("blend_ema", SPEC_D1, {"blend_against": "plan"}),
]
PARAMS = {"scale": jnp.float32(1.0)}


@pytest.fixture(scope="module")
def env():
  return ToyEnv()


@pytest.fixture(scope="module")
def reset_keys():
  return jax.random.split(jax.random.PRNGKey(3), B)


def _run(env, executor, reset_keys, *, seamy=True, loop="flat", **kw):
  fn = rollouts.make_rollout(
    env, ToyPolicy(executor.spec.L, seamy), executor, horizon=T, loop=loop, **kw
  )
  return fn, fn(PARAMS, jax.random.PRNGKey(0), reset_keys=reset_keys)


@pytest.mark.parametrize(
  "name,spec,opts",
  CASES,
  ids=[f"{n}-O{s.O}-d{s.d}-{'-'.join(o.values()) or 'raw'}" for n, s, o in CASES],
)
def test_matches_python_loop(env, reset_keys, name, spec, opts):
  executor = chunking.make_executor(name, spec, **opts)
  _, traj = _run(env, executor, reset_keys)
  K = chunking.num_queries(executor, T)
  chex.assert_shape(traj.actions, (B, T, A))
  chex.assert_shape(traj.chunks, (B, K, spec.L, A))
  chex.assert_shape(traj.history, (B, K, P_HIST, A))
  chex.assert_shape([traj.valid, traj.done, traj.rewards], (B, T))
  for b in range(B):
    actions, chunks, hists, masks = python_replay(env, executor, reset_keys[b], PARAMS, P_HIST)
    np.testing.assert_allclose(traj.actions[b], actions, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(traj.chunks[b], chunks, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(traj.history[b], hists, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(traj.history_mask[b], masks)
  # The executor's own reference loop on the returned chunks agrees as well.
  replay = jax.vmap(lambda c: chunking.execute_chunks(executor, c, T))(traj.chunks)
  np.testing.assert_allclose(traj.actions, replay, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
  "name,spec", [("blend", SPEC_D1), ("temporal_ensemble", SPEC_D0), ("none", SPEC_O0)]
)
def test_loop_structures_agree(env, reset_keys, name, spec):
  # The library's loops (flat, host) and the benchmark's profiling loops (unrolled, nested,
  # built from RolloutFn's step pieces) give the same trajectories. T = 11 is not a multiple
  # of S = 2 or 3: the period loops run their remainder path.
  executor = chunking.make_executor(name, spec)
  opts = dict(deterministic=False, jitter=50.0, record_obs=True)
  _, flat = _run(env, executor, reset_keys, **opts)
  _, host = _run(env, executor, reset_keys, loop="host", **opts)
  chex.assert_trees_all_close(flat, host, rtol=1e-6, atol=1e-6)
  assert rollouts.LOOPS == ("flat", "host") and bench_rollout.LOOPS[:2] == rollouts.LOOPS
  for loop in bench_rollout.PERIOD_LOOPS:
    fn = bench_rollout.make_loop_rollout(
      env, ToyPolicy(executor.spec.L), executor, horizon=T, loop=loop, **opts
    )
    other = fn(PARAMS, jax.random.PRNGKey(0), reset_keys=reset_keys)
    chex.assert_trees_all_close(flat, other, rtol=1e-6, atol=1e-6)


def test_noise_scale_scales_the_sampled_deviation(env, reset_keys):
  # Sampled chunks are mean + scale * std * ε with the same ε: the deviation from the mean
  # chunk (deterministic rollout, same episodes) halves with the scale, on the first query.
  executor = chunking.make_executor("blend", SPEC_D0)
  _, mean = _run(env, executor, reset_keys)
  _, full = _run(env, executor, reset_keys, deterministic=False)
  _, half = _run(env, executor, reset_keys, deterministic=False, noise_scale=0.5)
  dev_full = np.asarray(full.chunks[:, 0] - mean.chunks[:, 0])
  dev_half = np.asarray(half.chunks[:, 0] - mean.chunks[:, 0])
  assert np.abs(dev_full).max() > 1e-3
  np.testing.assert_allclose(dev_half, 0.5 * dev_full, rtol=1e-4, atol=1e-6)
  with pytest.raises(ValueError, match="noise_scale"):
    _run(env, executor, reset_keys, noise_scale=-1.0)


def test_host_loop_shares_the_env_step_across_executors(env, reset_keys):
  # Two executors (different query periods) over the same env step through one cached pair
  # of jitted batched env functions, each compiled once for this batch size.
  rollouts.clear_cache()
  for name, spec in (("blend", SPEC_D0), ("none", SPEC_O0)):
    _run(env, chunking.make_executor(name, spec), reset_keys, loop="host")
  fns = env_steps.batched_env(env)
  assert fns is env_steps.batched_env(env)
  assert fns.step._cache_size() == 1 and fns.reset_jit._cache_size() == 1
  with pytest.raises(ValueError, match="host"):
    fn, _ = _run(env, chunking.make_executor("blend", SPEC_D0), reset_keys, loop="host")
    fn.lower(PARAMS, reset_keys, jax.random.PRNGKey(0))


def test_host_loop_compiles_the_env_step_once_for_committed_params(env, reset_keys):
  # Restored params are committed to a device, fresh ones are not. A committed input commits a
  # jit's outputs, so without committing the reset's keys the first env step saw an
  # uncommitted state with a committed action and every later step a committed state: two
  # programs of the step in one process, and a persistent-cache miss in the next.
  rollouts.clear_cache()
  committed = jax.device_put(PARAMS, jax.devices()[0])
  executor = chunking.make_executor("blend", SPEC_D0)
  fn = rollouts.make_rollout(env, ToyPolicy(SPEC_D0.L), executor, horizon=T, loop="host")
  for params, keys in (
    (PARAMS, reset_keys),
    (committed, reset_keys),
    (committed, np.asarray(reset_keys)),
  ):
    fn(params, jax.random.PRNGKey(0), reset_keys=keys)
  fns = env_steps.batched_env(env)
  assert fns.step._cache_size() == 1 and fns.reset_jit._cache_size() == 1


def test_history_is_last_p_executed_actions(env, reset_keys):
  executor = chunking.make_executor("blend", SPEC_D1)
  _, traj = _run(env, executor, reset_keys)
  actions = np.asarray(traj.actions)
  S = SPEC_D1.S
  for k in range(traj.num_chunks):
    t_k = k * S
    # Executed actions before t_k, zero-padded on the left to p entries.
    padded = np.concatenate([np.zeros((B, P_HIST, A), np.float32), actions[:, :t_k]], axis=1)
    np.testing.assert_array_equal(traj.history[:, k], padded[:, -P_HIST:])
    expected_mask = (np.arange(P_HIST) >= P_HIST - min(t_k, P_HIST)).astype(np.float32)
    np.testing.assert_array_equal(
      traj.history_mask[:, k], np.broadcast_to(expected_mask, (B, P_HIST))
    )
  # k = 0: empty history; k = 1 (t = 2): two executed actions in the last two slots.
  np.testing.assert_array_equal(traj.history_mask[:, 1], [[0, 1, 1]] * B)


def _bjump(chunks, spec):
  """Mean over seams k >= 1 and j < O of ||c_k[j] - c_{k-1}[j+S]||_2 (docs/design.md §4)."""
  delta = jax.vmap(jax.vmap(lambda a, b: chunking.seam_discrepancy(a, b, spec)))(
    chunks[:, :-1], chunks[:, 1:]
  )
  return float(jnp.linalg.norm(delta, axis=-1).mean())


def test_bjump_zero_for_time_consistent_policy(env, reset_keys):
  spec = chunking.ChunkSpec(L=6, O=4, d=1)
  executor = chunking.make_executor("blend", spec)
  _, traj = _run(env, executor, reset_keys, seamy=False)
  assert _bjump(traj.chunks, spec) < 1e-6
  # Sanity: the seamy policy's overlapping predictions disagree.
  _, seamy = _run(env, executor, reset_keys, seamy=True)
  assert _bjump(seamy.chunks, spec) > 0.1


def test_blend_with_no_overlap_executes_raw_chunks(env, reset_keys):
  executor = chunking.make_executor("blend", SPEC_O0)
  _, traj = _run(env, executor, reset_keys)
  raw_stream = np.asarray(traj.chunks).reshape(B, -1, A)[:, :T]  # S = L: back to back
  np.testing.assert_array_equal(traj.actions, raw_stream)


def test_compiles_once_for_new_keys_and_params(env, reset_keys):
  executor = chunking.make_executor("blend", SPEC_D0)
  fn = rollouts.make_rollout(env, ToyPolicy(SPEC_D0.L), executor, horizon=T, deterministic=False)
  traj_a = fn(PARAMS, jax.random.PRNGKey(1), B)
  traj_b = fn({"scale": jnp.float32(2.0)}, jax.random.PRNGKey(2), B)
  traj_c = fn(PARAMS, jax.random.PRNGKey(5), reset_keys=reset_keys)
  assert fn.trace_count == 1
  assert float(jnp.abs(traj_a.actions - traj_b.actions).max()) > 1e-3
  chex.assert_shape(traj_c.actions, (B, T, A))
  # The convenience caches the compiled function on its static arguments.
  rollouts.clear_cache()
  policy = ToyPolicy(SPEC_D0.L)
  for seed in (0, 1):
    rollouts.rollout(
      env,
      policy,
      PARAMS,
      jax.random.PRNGKey(seed),
      executor=executor,
      num_envs=B,
    )
  (cached,) = rollouts._CACHE.values()  # pylint: disable=protected-access
  assert cached.trace_count == 1 and cached.horizon == env.horizon


def test_sampled_chunks(env, reset_keys):
  executor = chunking.make_executor("latest", SPEC_D0)
  _, mean_traj = _run(env, executor, reset_keys, seamy=False)
  _, traj = _run(env, executor, reset_keys, seamy=False, deterministic=False)
  # The time-only policy ignores history: the sample minus the mean is the noise,
  # N(0, exp(-1)^2) per entry.
  noise = np.asarray(traj.chunks - mean_traj.chunks) / np.exp(-1.0)
  assert abs(noise.mean()) < 0.3 and 0.8 < noise.std() < 1.2
  replay = jax.vmap(lambda c: chunking.execute_chunks(executor, c, T))(traj.chunks)
  np.testing.assert_allclose(traj.actions, replay, rtol=1e-6, atol=1e-6)


def test_done_valid_success_and_final_metrics(env, reset_keys):
  executor = chunking.make_executor("blend", SPEC_D0)
  keys = jax.random.split(jax.random.PRNGKey(11), 16)
  _, traj = _run(env, executor, keys)
  stop_at = np.asarray(jax.vmap(env.reset)(keys).info["stop_at"])
  assert (stop_at <= T).any() and (stop_at > T).any()  # both cases covered
  steps = np.arange(T)[None]
  last = np.minimum(stop_at, T)[:, None]  # step index t+1 at which done is set
  # Step t leads to env time t+1; valid until and including the step that set done.
  np.testing.assert_array_equal(traj.valid, (steps < last).astype(np.float32))
  np.testing.assert_array_equal(traj.done, (steps + 1 >= last).astype(np.float32))
  np.testing.assert_array_equal(traj.success, (stop_at <= T).astype(np.float32))
  np.testing.assert_array_equal(traj.rewards.sum(1), (stop_at <= T).astype(np.float32))
  np.testing.assert_array_equal(traj.final_metrics["t"], last[:, 0].astype(np.float32))
  valid_sum = (np.asarray(traj.applied_actions) * np.asarray(traj.valid)[..., None]).sum((1, 2))
  np.testing.assert_allclose(traj.final_metrics["action_sum"], valid_sum, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(traj.chunk_valid, traj.valid[:, :: SPEC_D0.S])
  assert traj.observations is None


def test_jitter_holds_previous_command(env):
  executor = chunking.make_executor("blend", SPEC_D1)
  keys = jax.random.split(jax.random.PRNGKey(7), 64)
  _, clean = _run(env, executor, keys)
  _, jit0 = _run(env, executor, keys, jitter=0.0)
  _, jittered = _run(env, executor, keys, jitter=100.0)
  np.testing.assert_array_equal(jit0.applied_actions, jit0.actions)
  # Commands (and so histories) do not depend on the applied action in the toy env.
  np.testing.assert_allclose(jittered.actions, clean.actions, rtol=1e-6, atol=1e-6)
  cmd, applied = np.asarray(jittered.actions), np.asarray(jittered.applied_actions)
  np.testing.assert_array_equal(applied[:, 0], cmd[:, 0])  # the first step is never held
  same = np.all(applied[:, 1:] == cmd[:, 1:], axis=-1)
  held = np.all(applied[:, 1:] == cmd[:, :-1], axis=-1)
  assert np.all(same | held)
  # j = Δ = 100 ms: P(hold) = E[clip(U(-100, 100), 0, 100)] / 100 = 0.5 * 0.5 = 0.25.
  # 640 draws: binomial std 0.017.
  rate = float(np.mean(held & ~same))
  assert 0.19 < rate < 0.31, rate
  valid_sum = (applied * np.asarray(jittered.valid)[..., None]).sum((1, 2))
  np.testing.assert_allclose(jittered.final_metrics["action_sum"], valid_sum, rtol=1e-5, atol=1e-5)


def test_rejects_bad_arguments(env, reset_keys):
  executor = chunking.make_executor("blend", SPEC_D0)
  for loop in ("while", "unrolled", "nested"):  # the period loops live in the benchmark
    with pytest.raises(ValueError, match="loop"):
      rollouts.make_rollout(env, ToyPolicy(5), executor, horizon=T, loop=loop)

  class NoClock(ToyEnv):
    control_hz = None

  with pytest.raises(ValueError, match="control_hz"):
    rollouts.make_rollout(NoClock(), ToyPolicy(5), executor, horizon=T, jitter=10.0)
  fn = rollouts.make_rollout(env, ToyPolicy(4), executor, horizon=T)
  with pytest.raises(ValueError, match="L=5"):
    fn(PARAMS, jax.random.PRNGKey(0), reset_keys=reset_keys)


def test_keys_typed_or_raw_and_empty_batches(env, reset_keys):
  # Typed keys (jax.random.key) give the same trajectory as the raw uint32 keys they wrap.
  fn = rollouts.make_rollout(env, ToyPolicy(5), chunking.make_executor("blend", SPEC_D0), horizon=T)
  raw = fn(PARAMS, jax.random.PRNGKey(0), reset_keys=reset_keys)
  typed = fn(
    PARAMS,
    jax.random.wrap_key_data(jax.random.PRNGKey(0)),
    reset_keys=jax.random.wrap_key_data(reset_keys),
  )
  np.testing.assert_array_equal(typed.actions, raw.actions)
  np.testing.assert_array_equal(fn(PARAMS, jax.random.key(3), 2).actions.shape, (2, T, A))
  with pytest.raises(ValueError, match="reset_keys must hold at least one key"):
    fn(PARAMS, jax.random.PRNGKey(0), reset_keys=reset_keys[:0])
  with pytest.raises(ValueError, match="key must be a PRNG key"):
    fn(PARAMS, jnp.zeros(3), 2)


def test_the_history_length_is_the_policy_s_and_the_spec_is_the_cache_key(env, reset_keys):
  class NoConfig(ToyPolicy):
    config = None

  executor = chunking.make_executor("blend", SPEC_D0)
  with pytest.raises(ValueError, match=r"policy.config.p \(an int >= 0"):
    rollouts.make_rollout(env, NoConfig(5), executor, horizon=T)
  assert rollouts.make_rollout(env, ToyPolicy(5, p=2), executor, horizon=T).history_len == 2
  # Equal specs are one compiled rollout; any static difference is another.
  spec = rollouts.RolloutSpec(executor=executor, horizon=T, jitter=0)
  assert spec == rollouts.RolloutSpec(executor=executor, horizon=np.int64(T), jitter=0.0)
  assert hash(spec) == hash(rollouts.RolloutSpec(executor=executor, horizon=T, jitter=0.0))
  assert spec != dataclasses.replace(spec, deterministic=False)
  rollouts.clear_cache()
  policy = ToyPolicy(5)
  for deterministic in (True, True, False):
    rollouts.rollout(
      env,
      policy,
      PARAMS,
      jax.random.PRNGKey(0),
      executor=executor,
      horizon=T,
      reset_keys=reset_keys,
      deterministic=deterministic,
    )
  assert len(rollouts._CACHE) == 2  # pylint: disable=protected-access
  for bad, match in (
    (dict(horizon=0), "horizon"),
    (dict(noise_scale=-1.0), "noise_scale"),
    (dict(jitter=-5.0), "jitter"),
    (dict(loop="while"), "loop"),
    (dict(executor="blend"), "executor"),
  ):
    with pytest.raises(ValueError, match=match):
      rollouts.RolloutSpec(**{"executor": executor, "horizon": T, **bad})


def test_arm_reach_rollout_is_finite():
  envs = pytest.importorskip("envs")
  if not hasattr(envs, "make"):
    pytest.skip("envs.make not available yet")
  from cfjax import networks  # pylint: disable=import-outside-toplevel

  env = envs.make("arm_reach")
  spec = chunking.ChunkSpec(L=4, O=2, d=1)
  config = networks.NetworkConfig(L=spec.L, p=2, hidden_sizes=(16,), embed_size=4)
  policy = networks.make_policy(config, env.observation_size, env.action_size, env.vocab)
  params = policy.init(jax.random.PRNGKey(0))
  traj = rollouts.rollout(
    env,
    policy,
    params,
    jax.random.PRNGKey(1),
    executor=chunking.make_executor("blend", spec),
    num_envs=2,
    horizon=6,
    deterministic=False,
    record_obs=True,
  )
  chex.assert_shape(traj.actions, (2, 6, env.action_size))
  chex.assert_shape(traj.observations, (2, 6, env.observation_size))
  chex.assert_tree_all_finite(traj)
