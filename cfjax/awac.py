"""Continuity-constrained AWAC fine-tuning (docs/design.md §3; paper Sec. awac).

Data are *episodes* of executed (post-blend) actions: the demonstrations, and a ring buffer of
the current policy's batched rollouts with the blending executor. Both use one layout,
:class:`cfjax.data.replay.Episodes`, and one set of samplers (:mod:`cfjax.data.replay`).

Decision state of step t: ``s_t = (o_t, h̃_k, l)`` where ``k = t // S`` is the chunk that
produced ``ã_t`` and ``h̃_k = (ã_{t_k-p}, ..., ã_{t_k-1})`` its executed history (zero-padded
before the episode start). The history is recomputed from the stored executed actions, so it
is exactly what the rollout handed the policy (rollouts query at multiples of S; demonstration
steps are grouped into chunks the same way).

Critics (IQL practice, our choice where the paper is silent): twin Q heads regressed to
``r + γ (1 - terminal) V(s')``; V fitted by expectile regression to the minimum of the *target*
twin Qs, which follow the online Qs by Polyak averaging. ``terminal`` is 1 only on the step that
latched success (a time limit is not terminal). The Q network also reads the step's position
``j = t - t_k`` inside its chunk.

Actor: on chunk windows ``k`` aligned to query times (``t_k = k S``, ``k >= 1``): the AWAC term
on the S executed positions with weights ``clip(exp(max(0, A)/τ), 1, w_max)`` from the target
critics, the TV/curvature terms on the raw chunk, the seam term against ``sg(c_{k-1})`` (the
current policy on window k-1), ``β KL(π_θ || π_old)`` with π_old the policy at the start of the
iteration, and ``-λ_H H(π_θ)`` (:func:`cfjax.rl_losses.awac_policy_loss`), plus the L1 prior.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from cfjax import bc as bc_lib
from cfjax import distributed
from cfjax import heads
from cfjax import losses
from cfjax import normalization
from cfjax import rl_losses
from cfjax.chunking import ChunkSpec
from cfjax.data import replay as replay_lib
from cfjax.data.replay import Episodes, Replay, Transitions


LIKELIHOOD_POSITIONS = ("chunk", "committed")


@dataclasses.dataclass(frozen=True)
class AWACConfig:
  """Settings of the AWAC stage; frozen and hashable.

  Its defaults are the paper's where it gives one and generic otherwise; the recommended
  recipe is built by :mod:`cfjax.config` (the table in docs/design.md §9).

  Attributes:
    batch_size: transitions (critic) and chunk windows (actor) per update.
    actor_lr, critic_lr: Adam step sizes.
    grad_clip: global-norm clip of both.
    polyak: target-critic step size (``optax.incremental_update``).
    demo_fraction: share of each batch drawn from the demonstrations.
    updates_per_call: updates fused in one jitted call.
    lambda_prior: L1 parameter prior on the actor.
    log_std_floor: if set, the actor loss reads the policy's log-std (current and old) as
      ``max(log_std, log_std_floor)``, in the policy's normalised action units (the units
      every term of the actor loss is computed in). BC's NLL drives the
      log-std to its lower bound where the demos are precise; AWAC's ``log π`` of executed
      (blended, sampled) actions and the KL to the old policy would then scale as
      ``1 / σ²`` and swamp every other term. None: the policy's own log-std.
    likelihood_positions: where the advantage-weighted ``log π(ã_t | s_{t_k})`` of window k is
      taken. ``"chunk"`` (default): every valid position j < L, ``ã`` the action executed at
      ``t_k + j`` (whichever plan committed it); ``"committed"``: only the S steps chunk k
      committed itself. With O > 0 most executed actions come from the positions j >= S of
      earlier chunks (at O = 8, S = 2 the blend weights the new chunk 0 and 1/7), so
      ``"committed"`` leaves the positions that drive execution with no likelihood term (only
      the KL holds them): measured in docs/design.md §8.
    loss: the AWAC coefficients (τ, w_max, λs, β, λ_H, τ_e, γ).
  """

  batch_size: int = 256
  actor_lr: float = 1e-4
  critic_lr: float = 3e-4
  grad_clip: float = 1.0
  polyak: float = 0.005
  demo_fraction: float = 0.5
  updates_per_call: int = 50
  lambda_prior: float = losses.LAMBDA_PRIOR
  log_std_floor: float | None = None
  likelihood_positions: str = "chunk"
  loss: rl_losses.AWACLossConfig = rl_losses.AWACLossConfig()

  def __post_init__(self):
    for name in ("batch_size", "updates_per_call"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"AWACConfig.{name} must be an int >= 1, got {value!r}")
    for name in ("actor_lr", "critic_lr", "grad_clip"):
      if not getattr(self, name) > 0:
        raise ValueError(f"AWACConfig.{name} must be > 0, got {getattr(self, name)!r}")
    if self.log_std_floor is not None and not np.isfinite(self.log_std_floor):
      raise ValueError(
        f"AWACConfig.log_std_floor must be None or finite, got {self.log_std_floor!r}"
      )
    if not 0 < self.polyak <= 1:
      raise ValueError(f"AWACConfig.polyak must be in (0, 1], got {self.polyak!r}")
    if not 0 <= self.demo_fraction <= 1:
      raise ValueError(f"AWACConfig.demo_fraction must be in [0, 1], got {self.demo_fraction!r}")
    if self.likelihood_positions not in LIKELIHOOD_POSITIONS:
      raise ValueError(
        f"AWACConfig.likelihood_positions must be one of "
        f"{LIKELIHOOD_POSITIONS}, got {self.likelihood_positions!r}"
      )


def _concat(a, b):
  return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y], 0), a, b)


@struct.dataclass
class AWACState:
  """Everything the AWAC stage carries (and checkpoints)."""

  params: Any
  old_params: Any
  actor_opt: Any
  critic_params: Any
  target_q_params: Any
  critic_opt: Any
  step: jax.Array


def init_awac_state(critics, policy_params, key: jax.Array, config: AWACConfig) -> AWACState:
  """AWAC state from BC parameters and fresh critics (copies: the update donates its state, and
  the caller's ``policy_params`` stay usable)."""
  critic_params = critics.init(key)
  copy = lambda t: jax.tree_util.tree_map(jnp.copy, t)  # noqa: E731  (own buffers: donated)
  return AWACState(
    params=copy(policy_params),
    old_params=copy(policy_params),
    actor_opt=bc_lib.make_optimizer(config.actor_lr, config.grad_clip).init(policy_params),
    critic_params=critic_params,
    target_q_params=copy(critic_params["q"]),
    critic_opt=bc_lib.make_optimizer(config.critic_lr, config.grad_clip).init(critic_params),
    step=jnp.zeros((), jnp.int32),
  )


def critic_loss(critic_params, target_q_params, tr: Transitions, *, critics, config: AWACConfig):
  """``L_Q + L_V`` on one transition batch; returns ``(loss, metrics)``."""
  q_net, v_net = critics.q, critics.v
  cfg = config.loss
  next_v = v_net.apply(
    critic_params["v"], tr.next_obs, tr.next_history, tr.next_history_mask, tr.next_instruction
  )
  q = q_net.apply(
    critic_params["q"], tr.obs, tr.history, tr.history_mask, tr.instruction, tr.action, tr.position
  ).T  # [H, B]
  lq, metrics = rl_losses.q_loss(
    q, tr.reward, tr.terminal, jax.lax.stop_gradient(next_v), discount=cfg.discount, mask=tr.mask
  )
  q_target = q_net.apply(
    target_q_params, tr.obs, tr.history, tr.history_mask, tr.instruction, tr.action, tr.position
  ).T  # [H, B]
  v = v_net.apply(critic_params["v"], tr.obs, tr.history, tr.history_mask, tr.instruction)
  lv, v_metrics = rl_losses.value_loss(q_target, v, expectile=cfg.expectile, mask=tr.mask)
  metrics.update(v_metrics)
  return lq + lv, metrics


def actor_loss(
  params,
  old_params,
  critic_params,
  target_q_params,
  batch,
  steps: Transitions,
  *,
  policy,
  critics,
  spec: ChunkSpec,
  config: AWACConfig,
  key: jax.Array | None = None,
):
  """``L_total`` + L1 prior on window pairs; returns ``(loss, metrics)``.

  The policy's chunk Gaussians come from :func:`cfjax.heads.chunk_gaussian`: the Gaussian
  head's ``(μ, log σ)``; a clean-output flow head's denoiser ``(ĉ, log σ)`` at a noised copy of
  each executed window (``key``: one ``(ε, t)`` per window, the same for π and π_old, so the KL
  compares the two denoisers at one input; docs/design.md §10).

  Args:
    batch: :class:`cfjax.data.ChunkPairBatch` of executed windows (axis 1: k-1, k).
    steps: :class:`cfjax.data.replay.Transitions` ``[B, L]`` of the steps of window k at their
      own decision states (:func:`cfjax.data.replay.window_transitions`): the advantage of
      ``ã_{t_k+j}`` is ``min_h Q_target(s_{t_k+j}, ã_{t_k+j}, pos) - V(s_{t_k+j})`` with the
      inputs of :func:`critic_loss` for that transition.
  """
  num, L = batch.target.shape[0], spec.L
  obs_k, hist_k, hmask_k = batch.obs[:, 1], batch.history[:, 1], batch.history_mask[:, 1]
  ins_k = batch.instruction[:, 1]
  if key is None and heads.head_of(policy) == "flow":
    raise ValueError("awac.actor_loss of a flow head needs a key (its noise and flow times)")
  key_k, key_prev = jax.random.split(key) if key is not None else (None, None)
  state_k = (obs_k, hist_k, hmask_k, ins_k)
  state_prev = (batch.obs[:, 0], batch.history[:, 0], batch.history_mask[:, 0])
  state_prev += (batch.instruction[:, 0],)
  target_k = batch.target[:, 1]
  mean, log_std = heads.chunk_gaussian(policy, params, *state_k, target_k, key_k)
  prev_mean, _ = heads.chunk_gaussian(policy, params, *state_prev, batch.target[:, 0], key_prev)
  prev_mean = jax.lax.stop_gradient(prev_mean)
  mean_old, log_std_old = heads.chunk_gaussian(policy, old_params, *state_k, target_k, key_k)
  # Every term in normalised action units (docs/design.md §2): the likelihood, KL and entropy
  # gradients do not depend on the units, the continuity and seam terms do.
  net = policy.config
  mean, mean_old, prev_mean, target = (
    normalization.normalized_actions(net, x)
    for x in (mean, mean_old, prev_mean, batch.target[:, 1])
  )
  log_std, log_std_old = (normalization.normalized_log_std(net, x) for x in (log_std, log_std_old))
  if config.log_std_floor is not None:
    log_std = jnp.maximum(log_std, config.log_std_floor)
    log_std_old = jnp.maximum(log_std_old, config.log_std_floor)
  adv = jax.lax.stop_gradient(
    advantages(critic_params, target_q_params, steps, critics=critics)
  )  # [B, L]
  chunk_mask = batch.target_mask[:, 1]
  exec_mask = chunk_mask
  if config.likelihood_positions == "committed":
    exec_mask = chunk_mask * (jnp.arange(L) < spec.S)[None]
  prev_valid = batch.target_mask[:, 0]
  seam_mask = chunk_mask * jnp.concatenate(
    [prev_valid[:, spec.S :], jnp.zeros((num, spec.S), prev_valid.dtype)], axis=1
  )
  loss, metrics = rl_losses.awac_policy_loss_batch(
    mean,
    log_std,
    target,
    adv,
    exec_mask,
    chunk_mask,
    prev_mean,
    seam_mask,
    jax.lax.stop_gradient(mean_old),
    jax.lax.stop_gradient(log_std_old),
    spec,
    config.loss,
  )
  prior, prior_metrics = losses.l1_prior(params, config.lambda_prior)
  metrics.update(prior_metrics)
  metrics["awac/adv_mean"] = losses.masked_mean(adv, exec_mask)
  return loss + prior, metrics


def advantages(critic_params, target_q_params, steps: Transitions, *, critics) -> jax.Array:
  """``A = min_h Q_target(s, ã, pos) - V(s)`` of transitions with any leading shape ``[...]``
  (the same inputs as :func:`critic_loss`); returns ``[...]``."""
  lead = steps.action.shape[:-1]
  size = int(np.prod(lead))  # explicit: with p = 0 the history has no entries to infer -1 from
  flat = jax.tree_util.tree_map(lambda x: x.reshape((size,) + x.shape[len(lead) :]), steps)
  q = critics.q.apply(
    target_q_params,
    flat.obs,
    flat.history,
    flat.history_mask,
    flat.instruction,
    flat.action,
    flat.position,
  )  # [N, H]
  v = critics.v.apply(
    critic_params["v"], flat.obs, flat.history, flat.history_mask, flat.instruction
  )
  return (jnp.min(q, axis=-1) - v).reshape(lead)


def _make_batch_mixer(n_demo: int, n_online: int, mesh):
  """Returns ``mix(key, demos, replay, sampler)``: ``n_demo`` rows sampled from the
  demonstrations and ``n_online`` from the replay (from the demonstrations too while the replay
  is empty), concatenated, and constrained along the mesh's data axis when there is a mesh.

  ``sampler(key, episodes, count, num)`` draws ``num`` rows from the first ``count`` episodes.
  """

  def mix(key, demos: Episodes, replay: Replay, sampler):
    key_demo, key_online = jax.random.split(key)
    parts = []
    if n_demo:
      parts.append(sampler(key_demo, demos, demos.capacity, n_demo))
    if n_online:
      online = sampler(key_online, replay.episodes, replay.count, n_online)
      if not n_demo:
        parts.append(online)
      else:
        # While the replay is empty, draw those rows from the demonstrations too.
        fallback = sampler(key_online, demos, demos.capacity, n_online)
        parts.append(
          jax.tree_util.tree_map(lambda a, b: jnp.where(replay.count > 0, a, b), online, fallback)
        )
    out = parts[0]
    for part in parts[1:]:
      out = _concat(out, part)
    if mesh is not None:
      out = distributed.constrain_batch(out, mesh)
    return out

  return mix


def make_awac_update(policy, critics, spec: ChunkSpec, config: AWACConfig, mesh=None):
  """Returns jitted ``update(state, demos: Episodes, replay: Replay, key) -> (state, metrics)``.

  One call runs ``config.updates_per_call`` (critic, actor) update pairs and averages metrics.
  Batches mix ``demo_fraction`` demonstrations with online episodes (all demonstrations while
  the replay is empty).

  With a ``mesh`` (:func:`cfjax.distributed.make_mesh`) the sampled transition and window
  batches are constrained along the mesh's data axis and the state stays replicated (data
  parallelism). Pass the state, demos, replay and key replicated on the mesh
  (:func:`cfjax.distributed.replicate`). ``config.batch_size`` must divide by the device count.
  """
  actor_opt = bc_lib.make_optimizer(config.actor_lr, config.grad_clip)
  critic_opt = bc_lib.make_optimizer(config.critic_lr, config.grad_clip)
  p = policy.config.p
  if mesh is not None:
    distributed.check_batch_size(config.batch_size, mesh, "AWACConfig.batch_size")
  n_demo = int(round(config.batch_size * config.demo_fraction))
  sample = _make_batch_mixer(n_demo, config.batch_size - n_demo, mesh)

  def transitions(key, ep, count, num):
    return replay_lib.sample_transitions(key, ep, count, num, spec, p)

  def windows(key, ep, count, num):
    return replay_lib.sample_chunk_windows(key, ep, count, num, spec, p)

  def one_update(state: AWACState, key, demos: Episodes, replay: Replay):
    key_tr, key_win = jax.random.split(key)
    tr = sample(key_tr, demos, replay, transitions)
    (_, c_metrics), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
      state.critic_params, state.target_q_params, tr, critics=critics, config=config
    )
    c_updates, critic_opt_state = critic_opt.update(c_grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_updates)
    target_q = optax.incremental_update(critic_params["q"], state.target_q_params, config.polyak)
    batch, steps = sample(key_win, demos, replay, windows)
    (_, a_metrics), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
      state.params,
      state.old_params,
      critic_params,
      target_q,
      batch,
      steps,
      policy=policy,
      critics=critics,
      spec=spec,
      config=config,
      key=jax.random.fold_in(key_win, 1),  # a flow head's (ε, t); the Gaussian's draws no key
    )
    a_updates, actor_opt_state = actor_opt.update(a_grads, state.actor_opt, state.params)
    params = optax.apply_updates(state.params, a_updates)
    metrics = {
      **c_metrics,
      **a_metrics,
      "awac/actor_grad_norm": optax.tree.norm(a_grads),
      "critic/grad_norm": optax.tree.norm(c_grads),
    }
    return state.replace(
      params=params,
      actor_opt=actor_opt_state,
      critic_params=critic_params,
      target_q_params=target_q,
      critic_opt=critic_opt_state,
      step=state.step + 1,
    ), metrics

  def update(state: AWACState, demos: Episodes, replay: Replay, key: jax.Array):
    # π_old: the policy at the start of this call (the KL anchor of one iteration).
    state = state.replace(old_params=jax.tree_util.tree_map(jnp.copy, state.params))
    if mesh is not None:
      state = distributed.constrain_replicated(state, mesh)
    keys = jax.random.split(key, config.updates_per_call)
    state, metrics = jax.lax.scan(lambda s, k: one_update(s, k, demos, replay), state, keys)
    if mesh is not None:
      state = distributed.constrain_replicated(state, mesh)
    return state, jax.tree_util.tree_map(jnp.mean, metrics)

  return jax.jit(update, donate_argnums=(0,))
