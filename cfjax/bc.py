"""Behaviour cloning with seam and continuity losses (docs/design.md §2; paper Sec. history_policy).

One update on a batch of consecutive chunk-window pairs ``(k-1, k)`` (``cfjax.data``):

1. History corruption (paper Eq. history_dropout) of both windows' executed-action histories,
   one key per example. Scheduled sampling mixes window k's history toward the EMA actor's
   own prediction ``sg(â)`` of chunk k-1 where that chunk covers the step (history step
   ``t - p + i`` sits at position ``S - p + i`` of the chunk started at ``t - S``); window
   k-1's history is covered by nothing we compute, so α = 0 there.
2. The policy predicts both raw chunks; ``L_sup = L_BC + L_cont + L_bdry``
   (:func:`cfjax.losses.supervised_loss`) plus the L1 parameter prior.
3. Adam with global-norm clipping; the EMA actor follows with ``optax.incremental_update``.

``make_bc_update`` returns one jitted function that runs ``updates_per_call`` such updates in a
``lax.scan`` (one jit at the outer boundary, the train state donated).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from cfjax import data as data_lib
from cfjax import distributed
from cfjax import flow
from cfjax import flow_head
from cfjax import heads
from cfjax import history as history_lib
from cfjax import loss_checks
from cfjax import losses
from cfjax import networks
from cfjax import normalization
from cfjax.chunking import ChunkSpec


@dataclasses.dataclass(frozen=True)
class BCConfig:
  """Settings of the BC stage; frozen and hashable (a static jit argument).

  Its defaults are the paper's where it gives one and generic otherwise; the recommended
  recipe is built by :mod:`cfjax.config` (the table in docs/design.md §9).

  Attributes:
    batch_size: chunk-window pairs per update.
    learning_rate: Adam step size.
    grad_clip: global gradient-norm clip.
    ema_decay: decay of the EMA actor used for scheduled sampling.
    lambda_prior: L1 parameter prior coefficient (paper 2e-4).
    updates_per_call: updates fused in one jitted call (a ``lax.scan``).
    loss: the ``L_sup`` weights.
    history: history corruption and the α schedule (in BC update steps).
    rtc_train_delay: training-time RTC (flow head): each window's first ``d ~ U{0..D}``
      positions are given clean (flow time 1) and left out of its loss terms; 0 = off.
  """

  batch_size: int = 256
  learning_rate: float = 3e-4
  grad_clip: float = 1.0
  ema_decay: float = 0.995
  lambda_prior: float = losses.LAMBDA_PRIOR
  updates_per_call: int = 50
  loss: losses.SupervisedLossConfig = losses.SupervisedLossConfig()
  history: history_lib.HistoryConfig = history_lib.HistoryConfig()
  rtc_train_delay: int = 0

  def __post_init__(self):
    for name, low in (("batch_size", 1), ("updates_per_call", 1), ("rtc_train_delay", 0)):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"BCConfig.{name} must be an int >= {low}, got {value!r}")
    if not self.learning_rate > 0:
      raise ValueError(f"BCConfig.learning_rate must be > 0, got {self.learning_rate!r}")
    if not self.grad_clip > 0:
      raise ValueError(f"BCConfig.grad_clip must be > 0, got {self.grad_clip!r}")
    if not 0.0 <= self.ema_decay < 1.0:
      raise ValueError(f"BCConfig.ema_decay must be in [0, 1), got {self.ema_decay!r}")
    if not self.lambda_prior >= 0:
      raise ValueError(f"BCConfig.lambda_prior must be >= 0, got {self.lambda_prior!r}")


@struct.dataclass
class BCState:
  """Everything the BC stage carries (and checkpoints).

  Attributes:
    params: policy parameters.
    ema_params: EMA copy of the actor (scheduled-sampling predictions).
    opt_state: optax state.
    step: ``[] int32`` updates done.
  """

  params: Any
  ema_params: Any
  opt_state: Any
  step: jax.Array


def make_optimizer(learning_rate: float, grad_clip: float) -> optax.GradientTransformation:
  """Adam with global-norm clipping (BC and AWAC actor)."""
  return optax.chain(optax.clip_by_global_norm(grad_clip), optax.adam(learning_rate))


def init_bc_state(policy, key: jax.Array, config: BCConfig, params: Any = None) -> BCState:
  """Fresh BC state (new parameters unless ``params`` is given)."""
  if params is None:
    params = policy.init(key)
  opt_state = make_optimizer(config.learning_rate, config.grad_clip).init(params)
  ema_params = jax.tree_util.tree_map(jnp.copy, params)  # own buffers: the state is donated
  return BCState(
    params=params, ema_params=ema_params, opt_state=opt_state, step=jnp.zeros((), jnp.int32)
  )


def covering_positions(spec: ChunkSpec, p: int) -> tuple[jax.Array, jax.Array]:
  """Where chunk k-1 (started at ``t - S``) covers window k's history steps ``t-p..t-1``.

  Returns:
    ``(positions [p] int32, covered [p] float32)``: entry i (time ``t - p + i``) sits at
    position ``S - p + i`` of chunk k-1; covered where that position is in ``[0, L)``.
  """
  pos = spec.S - p + jnp.arange(p)
  covered = (pos >= 0) & (pos < spec.L)
  return jnp.clip(pos, 0, spec.L - 1).astype(jnp.int32), covered.astype(jnp.float32)


def corrupted_histories(
  key: jax.Array,
  batch: data_lib.ChunkPairBatch,
  prev_prediction,
  spec: ChunkSpec,
  alpha,
  config: history_lib.HistoryConfig,
  net_config: networks.NetworkConfig | None = None,
):
  """Corrupts both windows' histories, in the policy's normalised action coordinates.

  Each window's history (and window k's covering prediction) is mapped by
  :func:`cfjax.normalization.normalized_history` of that window's observation, corrupted there
  (drop to 0 = the demonstrations' mean action, noise σ per normalised dimension, the α mix)
  and mapped back to raw actions, the units the policy takes. Without an action normaliser
  (``net_config`` None or without one) the corruption acts on raw actions.

  Args:
    key: PRNG key for the whole batch.
    batch: window pairs, ``obs [B, 2, O]``, ``history [B, 2, p, A]``,
      ``history_mask [B, 2, p]``.
    prev_prediction: the EMA actor's raw chunk k-1 ``[B, L, A]``.
    spec: chunk geometry.
    alpha: scheduled-sampling ratio (scalar, may be traced).
    config: corruption rates.
    net_config: the policy's network config (its action normaliser).

  Returns:
    ``[B, 2, p, A]`` corrupted raw histories, 0 on padding.
  """
  chex.assert_rank([batch.history, prev_prediction], [4, 3])
  num, p = batch.history.shape[0], batch.history.shape[2]
  key_prev, key_new = jax.random.split(key)
  if p == 0:
    return batch.history
  net_config = networks.NetworkConfig() if net_config is None else net_config
  pos, covered = covering_positions(spec, p)
  prediction = prev_prediction[:, pos]  # [B, p, A]
  prediction_valid = jnp.broadcast_to(covered, (num, p))

  def corrupt(k, window, extra, a):
    obs, mask = batch.obs[:, window], batch.history_mask[:, window]
    to_unit = lambda h: normalization.normalized_history(net_config, obs, h)  # noqa: E731
    extra = () if extra is None else (to_unit(extra), prediction_valid)
    z = history_lib.corrupt_history_batch(
      k, to_unit(batch.history[:, window]), mask, *extra, q=config.q, sigma=config.sigma, alpha=a
    )
    raw = normalization.raw_history(net_config, obs, z)
    return jnp.where(mask[..., None] > 0, raw, 0.0).astype(batch.history.dtype)

  hist_prev = corrupt(key_prev, 0, None, 0.0)
  hist_new = corrupt(key_new, 1, prediction, alpha)
  return jnp.stack([hist_prev, hist_new], axis=1)


def apply_pair(policy, params, batch: data_lib.ChunkPairBatch, history: jax.Array):
  """Policy on both windows in one call: ``(mean, log_std)`` each ``[B, 2, L, A]``."""
  flat, unflat = _pair_axes(batch.obs.shape[0])
  instruction = flat(batch.instruction)
  mean, log_std = policy.apply(
    params, flat(batch.obs), flat(history), flat(batch.history_mask), instruction
  )
  return unflat(mean), unflat(log_std)


def _pair_axes(num: int):
  """``(flat, unflat)``: ``[B, 2, ...] -> [2B, ...]`` (both windows in one batch) and back."""
  return (
    lambda x: x.reshape((num * 2,) + x.shape[2:]),
    lambda x: x.reshape((num, 2) + x.shape[1:]),
  )


def bc_loss(
  params,
  ema_params,
  batch: data_lib.ChunkPairBatch,
  key: jax.Array,
  step,
  *,
  policy,
  spec: ChunkSpec,
  config: BCConfig,
):
  """``L_sup`` + prior on one batch of window pairs; returns ``(loss, metrics)`` (the flow
  head's: :func:`flow_bc_loss`)."""
  if heads.head_of(policy) == "flow":
    return flow_bc_loss(
      params, ema_params, batch, key, step, policy=policy, spec=spec, config=config
    )
  mean_ema, _ = policy.apply(
    ema_params,
    batch.obs[:, 0],
    batch.history[:, 0],
    batch.history_mask[:, 0],
    batch.instruction[:, 0],
  )
  alpha = _alpha(step, config)
  net = policy.config
  history = corrupted_histories(
    key, batch, jax.lax.stop_gradient(mean_ema), spec, alpha, config.history, net
  )
  mean, log_std = apply_pair(policy, params, batch, history)
  # Every term in normalised action units (docs/design.md §2).
  mean = normalization.normalized_actions(net, mean)
  log_std = normalization.normalized_log_std(net, log_std)
  target = normalization.normalized_actions(net, batch.target)
  return _likelihood_loss(mean, log_std, target, batch.target_mask, params, alpha, spec, config)


def _likelihood_loss(mean, log_std, target, mask, params, alpha, spec, config: BCConfig):
  """``(L_sup + prior, metrics)`` of per-entry Gaussian predictions of both windows: ``mean,
  log_std, target [B, 2, L, A]`` in normalised action units, ``mask [B, 2, L]`` (the Gaussian
  head's means; a clean-chunk flow head's estimates), with the BC fit of window k."""
  pairs = (mean, log_std, target)
  sup, metrics = losses.supervised_loss_batch(
    *(x[:, 0] for x in pairs), mask[:, 0], *(x[:, 1] for x in pairs), mask[:, 1], spec, config.loss
  )
  metrics.update(fit_metrics(mean[:, 1], target[:, 1], mask[:, 1]))
  return _with_prior(sup, metrics, params, alpha, config)


def _alpha(step, config: BCConfig):
  """The scheduled-sampling ratio α at BC update ``step``."""
  hc = config.history
  return history_lib.alpha_schedule(
    step, warmup_steps=hc.warmup_steps, ramp_steps=hc.ramp_steps, alpha_max=hc.alpha_max
  )


def _with_prior(sup, metrics, params, alpha, config: BCConfig):
  """``(L_sup + L1 prior, metrics)`` with the prior's metrics, ``bc/loss`` and ``bc/alpha``."""
  prior, prior_metrics = losses.l1_prior(params, config.lambda_prior)
  metrics.update(prior_metrics)
  loss = sup + prior
  metrics["bc/loss"] = loss
  metrics["bc/alpha"] = alpha
  return loss, metrics


def flow_bc_loss(
  params,
  ema_params,
  batch: data_lib.ChunkPairBatch,
  key: jax.Array,
  step,
  *,
  policy,
  spec: ChunkSpec,
  config: BCConfig,
):
  """The flow head's ``L_sup`` + prior (docs/design.md §10); returns ``(loss, metrics)``.

  Each window's target chunk, in the head's data space (:meth:`FlowPolicy.normalized_chunk`),
  gets its own noise ε and flow time t (:func:`cfjax.flow_head.training_noise_and_times`: the
  head's time distribution and zero-time share). The likelihood term: for
  ``flow_output="clean"`` the BC likelihood (``--bc-loss``, the Gaussian head's) of the chunk
  under the head's clean estimate ``ĉ`` and log-std at ``(x_t, t)``; for ``"velocity"`` the
  flow-matching loss (``bc/flow``). The continuity and seam terms act on the clean-chunk
  estimates of both windows (``ĉ = x_t + (1 - t) v`` for ``"velocity"``), mapped to the
  normalised action units the Gaussian head's terms use (so the seam compares one absolute
  time under both windows' residual offsets). Scheduled sampling reads the EMA actor's
  deterministic chunk (:meth:`FlowPolicy.draw` at temperature 0), drawn only
  when there is a history to corrupt. With ``config.rtc_train_delay`` D, each window's first
  ``d ~ U{0..D}`` positions are given clean (``x = z``, flow time 1: :func:`flow.prefix_times`)
  and every term's mask leaves them out (training-time RTC, Black et al. 2025).
  """
  num = batch.obs.shape[0]
  net = policy.config
  key_hist, key_noise, key_time = jax.random.split(key, 3)
  alpha = _alpha(step, config)
  prev_prediction = jnp.zeros_like(batch.target[:, 0])
  if net.p > 0:
    state0 = (batch.obs[:, 0], batch.history[:, 0], batch.history_mask[:, 0])
    prev_prediction = policy.draw(ema_params, *state0, batch.instruction[:, 0], key, 0.0)
  history = corrupted_histories(
    key_hist, batch, jax.lax.stop_gradient(prev_prediction), spec, alpha, config.history, net
  )
  flat, unflat = _pair_axes(num)
  obs = flat(batch.obs)
  z = policy.normalized_chunk(obs, flat(batch.target))
  noise, t = flow_head.training_noise_and_times(net, key_noise, key_time, z)
  mask = batch.target_mask
  if config.rtc_train_delay:  # training-time RTC: a clean prefix of d ~ U{0..D} positions
    d = jax.random.randint(jax.random.fold_in(key, 3), (num * 2,), 0, config.rtc_train_delay + 1)
    t = flow.prefix_times(t, z.shape[1], d)
    mask = mask * unflat((jnp.arange(z.shape[1])[None] >= d[:, None]).astype(mask.dtype))
  x_t = flow.interpolate(noise, z, t)
  state = (obs, flat(history), flat(batch.history_mask), flat(batch.instruction))
  if net.flow_output == "clean":
    estimate, log_std = policy.denoise(params, *state, x_t, t)
    mean = unflat(normalization.normalized_actions(net, policy.raw_chunk(obs, estimate)))
    target = normalization.normalized_actions(net, batch.target)
    return _likelihood_loss(mean, unflat(log_std), target, mask, params, alpha, spec, config)
  v = policy.velocity(params, *state, x_t, t)
  estimate = flow.clean_estimate(x_t, v, t)
  chunk = unflat(normalization.normalized_actions(net, policy.raw_chunk(obs, estimate)))
  fm = jax.vmap(flow.flow_matching_loss)(v, noise, z, flat(mask)).reshape(num, 2)

  def per_example(fm_pair, chunk_pair, mask_pair):
    return losses.structured_loss(
      fm_pair[1],
      fm_pair[0],
      chunk_pair[0],
      mask_pair[0],
      chunk_pair[1],
      mask_pair[1],
      spec,
      config.loss,
      {"bc/flow": fm_pair[1]},
    )

  sup, metrics = loss_checks.batch_mean(per_example, fm, chunk, mask)
  return _with_prior(sup, metrics, params, alpha, config)


def fit_metrics(mean: jax.Array, target: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
  """Mean absolute error of chunk means in normalised action units, per action dimension.

  Args:
    mean, target: ``[B, L, A]`` (normalised units).
    mask: ``[B, L]``.

  Returns:
    ``bc/mae`` (mean over dimensions) and ``bc/mae/<a>`` for each dimension ``a``.
  """
  per_dim = jax.vmap(lambda err: losses.masked_mean(err, mask), in_axes=-1)(
    jnp.abs(mean - target)
  )  # [A]
  out = {"bc/mae": jnp.mean(per_dim)}
  out.update({f"bc/mae/{a}": per_dim[a] for a in range(per_dim.shape[0])})
  return out


def make_bc_update(policy, spec: ChunkSpec, config: BCConfig, mesh=None):
  """Returns jitted ``update(state, demos, key) -> (state, metrics)``.

  ``demos`` is a :class:`cfjax.data.DemoSet` of jax arrays (passed, not baked in); one call
  runs ``config.updates_per_call`` updates and returns the metrics averaged over them.

  With a ``mesh`` (:func:`cfjax.distributed.make_mesh`) each sampled batch is constrained
  along the mesh's data axis and the state stays replicated, so XLA splits the batch over the
  devices (data parallelism; gradients are all-reduced by the partitioner). Pass the state,
  demos and key replicated on the mesh (:func:`cfjax.distributed.replicate`).
  ``config.batch_size`` must divide by the device count.
  """
  optimizer = make_optimizer(config.learning_rate, config.grad_clip)
  p = policy.config.p
  if mesh is not None:
    distributed.check_batch_size(config.batch_size, mesh, "BCConfig.batch_size")

  def one_update(state: BCState, key, demos):
    key_batch, key_hist = jax.random.split(key)
    batch = data_lib.sample_chunk_pairs(key_batch, demos, spec, p, config.batch_size)
    if mesh is not None:
      batch = distributed.constrain_batch(batch, mesh)
    grad_fn = jax.value_and_grad(bc_loss, has_aux=True)
    (_, metrics), grads = grad_fn(
      state.params,
      state.ema_params,
      batch,
      key_hist,
      state.step,
      policy=policy,
      spec=spec,
      config=config,
    )
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema_params = optax.incremental_update(params, state.ema_params, 1.0 - config.ema_decay)
    metrics["bc/grad_norm"] = optax.tree.norm(grads)
    return BCState(
      params=params, ema_params=ema_params, opt_state=opt_state, step=state.step + 1
    ), metrics

  def update(state: BCState, demos: data_lib.DemoSet, key: jax.Array):
    if mesh is not None:
      state = distributed.constrain_replicated(state, mesh)
    keys = jax.random.split(key, config.updates_per_call)
    state, metrics = jax.lax.scan(lambda s, k: one_update(s, k, demos), state, keys)
    if mesh is not None:
      state = distributed.constrain_replicated(state, mesh)
    return state, jax.tree_util.tree_map(jnp.mean, metrics)

  return jax.jit(update, donate_argnums=(0,))


FIT_WINDOWS = 1024  # demonstration windows of the reported BC fit


def fit_errors(
  policy, params, demos: data_lib.DemoSet, spec: ChunkSpec, key: jax.Array, num=FIT_WINDOWS
) -> dict[str, float]:
  """The BC fit of ``params``: :func:`fit_metrics` of the chunk means on ``num`` demonstration
  windows (sampled with ``key``) with their clean histories, as Python floats.

  What report.md shows for the final BC params (the training metric of the same name is on
  corrupted histories, averaged over the last logged updates).
  """
  batch = data_lib.sample_chunk_pairs(key, demos, spec, policy.config.p, num)
  return {k: float(v) for k, v in _fit(policy, params, batch).items()}


@functools.partial(jax.jit, static_argnums=0)
def _fit(policy, params, batch: data_lib.ChunkPairBatch):
  mean, _, target = clean_window_chunks(policy, params, batch)
  return fit_metrics(mean, target, batch.target_mask[:, 1])


def clean_window_chunks(policy, params, batch: data_lib.ChunkPairBatch, window: int = 1):
  """The policy on window ``window`` (0 or 1, S steps later) of ``batch`` with its clean
  history, in normalised action units: ``(mean, log_std, target)``, each ``[B, L, A]`` (the BC
  fit's inputs). For the flow head its deterministic chunk (temperature 0,
  ``--flow-deterministic``) stands in for the mean, with ``log_std`` None."""
  state = tuple(
    x[:, window] for x in (batch.obs, batch.history, batch.history_mask, batch.instruction)
  )
  net = policy.config
  target = normalization.normalized_actions(net, batch.target[:, window])
  if heads.head_of(policy) == "flow":
    chunk = policy.draw(params, *state, jax.random.PRNGKey(0), 0.0)
    return normalization.normalized_actions(net, chunk), None, target
  mean, log_std = policy.apply(params, *state)
  return (
    normalization.normalized_actions(net, mean),
    normalization.normalized_log_std(net, log_std),
    target,
  )
