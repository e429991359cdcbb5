"""The chunked Gaussian policy, its configuration and state encoder (docs/design.md §1-§3);
the critics built on the same encoder are :mod:`cfjax.critics`.

The policy is ``π(c | o, h, l)``: a diagonal Gaussian over an ``[L, A]`` action chunk,
conditioned on the observation ``o``, the ``p``-step executed-action history ``h`` with its
validity mask, and the instruction tokens ``l`` (embedded, masked mean over non-pad tokens;
token id 0 is padding). The log-std is state dependent and bounded:
``log_std = lo + (hi - lo) * (tanh(x) + 1) / 2``.

The critics (:mod:`cfjax.critics`) act on the paper's decision state ``s = (o, h̃, l)``.
``Q(s, a, j)`` scores one executed action ``a [A]`` together with ``j``, the step's position
inside the plan of the chunk that produced it (one-hot over ``L``); twin Q heads with
independent parameters. ``V(s)`` scores the state only.

Factories ``make_policy`` / ``critics.make_critics`` close over a frozen :class:`NetworkConfig`
and return frozen, hashable objects with ``init(key) -> params`` and pure ``apply``
functions (batched inputs, leading axis ``B``), so they can be static jit arguments.

The fixed normalisers the config stores (observation and action shift/scale, and the maps
into and out of the normalised action units the losses use) are :mod:`cfjax.normalization`.
Running observation statistics are a separate pure piece, :mod:`cfjax.running_stats`; the
networks take whatever observation they are given.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, Sequence

from cfjax import _platform  # noqa: F401  (XLA flags before jax)

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cfjax import flow
from cfjax import normalization

_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
  "relu": nn.relu,
  "gelu": nn.gelu,
  "swish": nn.swish,
  "silu": nn.silu,
  "tanh": jnp.tanh,
  "elu": nn.elu,
}
_TRUNKS = ("mlp", "transformer")
HEADS = ("gaussian", "flow")
FLOW_OUTPUTS = ("clean", "velocity")
FLOW_TRUNKS = ("joint", "residual")
FLOW_TIME_INPUTS = ("chunk", "position")
FLOW_DETERMINISTIC = ("mean", "ode")  # the flow head's chunk at temperature 0
FLOW_ZERO_INPUTS = ("zero", "noise")  # the noisy chunk of its zero-time training share


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
  """Static network configuration; frozen and hashable (a valid static jit argument).

  Its defaults are the paper's where it gives one and generic otherwise; the recommended
  recipe is built by :mod:`cfjax.config` (the table in docs/design.md §9).

  Attributes:
    L: chunk length the policy emits.
    p: history length (executed actions) the networks read.
    hidden_sizes: MLP widths (policy trunk, critic trunks).
    activation: one of ``relu, gelu, swish, silu, tanh, elu``.
    trunk: policy trunk, ``"mlp"`` (default) or ``"transformer"`` over chunk positions.
    log_std_min, log_std_max: bounds of the tanh-squashed log-std.
    embed_size: instruction token embedding size.
    squash_mean: if True the chunk mean goes through ``tanh`` (actions in [-1, 1]).
    layer_norm: LayerNorm after each hidden Dense of the MLPs (a common critic stabiliser).
    transformer_dim, transformer_layers, transformer_heads: size of the optional
      transformer trunk (``transformer_dim`` divisible by ``transformer_heads``).
    num_q: number of Q heads (2 = twin Q).
    residual_obs_index: per action dim, the observation entry the chunk mean is relative to
      (``mean[..., a] += obs[index[a]]``, the raw observation), or -1; empty = absolute.
    obs_shift, obs_scale: fixed observation normalisation ``(obs - shift) / scale`` applied
      before every network reads the observation (per entry; empty = identity). Computed once
      from the training data (:func:`obs_normalizer`), stored with the config so a checkpoint
      rebuilds the same networks.
    obs_clip: with a normaliser, normalised observations are clipped to ``±obs_clip`` (an
      off-distribution state, e.g. a velocity spike, then cannot drive the networks arbitrarily
      far out of what they were trained on).
    action_shift, action_scale: the policy's output normalisation, per action dim: the chunk
      mean is ``shift + scale * net`` (before the residual offset) and the log-std
      ``bounded + log(scale)``, so ``log_std_min/max`` bound it in normalised units. Computed
      from the training actions (:func:`action_normalizer`); empty = identity.
    head: the chunk head, ``"gaussian"`` (this module's :class:`Policy`) or ``"flow"`` (a
      flow-matching velocity field, :class:`cfjax.flow_head.FlowPolicy`; MLP trunk only);
      :func:`cfjax.heads.make_policy` builds either.
    flow_steps, flow_output, flow_trunk, flow_time_input, flow_time_dist, flow_deterministic:
      the flow head's (docs/design.md §10) Euler steps K per chunk, output (``"clean"``: the
      clean chunk ĉ and a log-std per entry; or ``"velocity"``), trunk (``"joint"`` or
      ``"residual"``), flow-time input (``"chunk"``, or ``"position"``: flow checkpoints from
      before the field), the distribution of its training flow times
      (:func:`cfjax.flow.sample_times`) and its chunk at temperature 0 (``"mean"``: the clean
      estimate at flow time 0, the conditional mean; or ``"ode"``, the Euler integral from
      zero noise: flow checkpoints from before the field).
    flow_time_zero: the share of the flow head's training flow times set to 0 (the
      ``zero_share`` of :func:`cfjax.flow.sample_times`; flow checkpoints from before the
      field: 0).
    flow_time_zero_input: the noisy chunk those pairs read (with ``flow_time_zero`` > 0):
      ``"zero"``, ``x_0 = 0``, the input the mean chunk is computed from; or ``"noise"``, ``x_0
      = ε`` as any pair at t = 0 (flow checkpoints from before the field).
    normalize_history: with an action normaliser, the networks read the executed-action
      history in the same normalised coordinates as the chunk targets
      (:func:`normalized_history`: relative to the residual offset, then ``(h - shift) /
      scale``) instead of raw. Checkpoints written before this field read raw histories:
      :meth:`from_dict` of a dict without it gives False.
  """

  L: int = 10
  p: int = 4
  hidden_sizes: tuple[int, ...] = (256, 256)
  activation: str = "swish"
  trunk: str = "mlp"
  log_std_min: float = -5.0
  log_std_max: float = 0.5
  embed_size: int = 32
  squash_mean: bool = False
  layer_norm: bool = False
  transformer_dim: int = 64
  transformer_layers: int = 2
  transformer_heads: int = 4
  num_q: int = 2
  residual_obs_index: tuple[int, ...] = ()
  obs_shift: tuple[float, ...] = ()
  obs_scale: tuple[float, ...] = ()
  obs_clip: float = 5.0
  action_shift: tuple[float, ...] = ()
  action_scale: tuple[float, ...] = ()
  normalize_history: bool = True
  head: str = "gaussian"
  flow_steps: int = 10
  flow_output: str = "clean"
  flow_trunk: str = "joint"
  flow_time_input: str = "chunk"
  flow_time_dist: str = "uniform"
  flow_deterministic: str = "mean"
  flow_time_zero: float = 0.9
  flow_time_zero_input: str = "zero"

  def __post_init__(self):
    for name in (
      "L",
      "flow_steps",
      "embed_size",
      "transformer_dim",
      "transformer_layers",
      "transformer_heads",
      "num_q",
    ):
      check_size(f"NetworkConfig.{name}", getattr(self, name))
    if isinstance(self.p, bool) or not isinstance(self.p, int) or self.p < 0:
      raise ValueError(f"NetworkConfig.p must be an int >= 0, got {self.p!r}")
    if not isinstance(self.normalize_history, bool):
      raise ValueError(
        f"NetworkConfig.normalize_history must be a bool, got {self.normalize_history!r}"
      )
    if isinstance(self.hidden_sizes, list):
      object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
    for name in _TUPLE_FIELDS[1:]:  # the float/int vectors, also from numpy
      if isinstance(getattr(self, name), (list, np.ndarray)):
        object.__setattr__(self, name, tuple(np.asarray(getattr(self, name)).tolist()))
    for kind in ("obs", "action"):
      shift, scale = getattr(self, f"{kind}_shift"), getattr(self, f"{kind}_scale")
      if len(shift) != len(scale):
        raise ValueError(
          f"NetworkConfig.{kind}_shift and {kind}_scale must have the same "
          f"length, got {len(shift)} and {len(scale)}"
        )
      if any(not math.isfinite(float(v)) for v in shift) or any(
        not (math.isfinite(float(v)) and float(v) > 0) for v in scale
      ):
        raise ValueError(
          f"NetworkConfig.{kind}_shift must be finite and {kind}_scale finite and > 0"
        )
    if any(
      isinstance(i, bool) or not isinstance(i, int) or i < -1 for i in self.residual_obs_index
    ):
      raise ValueError(
        f"NetworkConfig.residual_obs_index must hold ints >= -1 (-1: no offset), "
        f"got {self.residual_obs_index!r}"
      )
    if (
      not isinstance(self.hidden_sizes, tuple)
      or not self.hidden_sizes
      or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden_sizes)
    ):
      raise ValueError(
        f"NetworkConfig.hidden_sizes must be a non-empty tuple of ints >= 1, "
        f"got {self.hidden_sizes!r}"
      )
    for name, allowed in (
      ("activation", sorted(_ACTIVATIONS)),
      ("trunk", _TRUNKS),
      ("head", HEADS),
      ("flow_output", FLOW_OUTPUTS),
      ("flow_trunk", FLOW_TRUNKS),
      ("flow_time_input", FLOW_TIME_INPUTS),
      ("flow_time_dist", flow.TIME_DISTS),
      ("flow_deterministic", FLOW_DETERMINISTIC),
      ("flow_time_zero_input", FLOW_ZERO_INPUTS),
    ):
      if (value := getattr(self, name)) not in allowed:
        raise ValueError(f"NetworkConfig.{name} must be one of {allowed}, got {value!r}")
    if self.head == "flow" and self.trunk != "mlp":
      raise ValueError(f"NetworkConfig.head='flow' has an MLP trunk only, got trunk={self.trunk!r}")
    if not float(self.log_std_min) < float(self.log_std_max):
      raise ValueError(
        f"NetworkConfig.log_std_min must be < log_std_max, got "
        f"log_std_min={self.log_std_min!r}, log_std_max={self.log_std_max!r}"
      )
    if not 0.0 <= float(self.flow_time_zero) < 1.0:
      raise ValueError(
        f"NetworkConfig.flow_time_zero must be in [0, 1), got {self.flow_time_zero!r}"
      )
    if not float(self.obs_clip) > 0:
      raise ValueError(f"NetworkConfig.obs_clip must be > 0, got {self.obs_clip!r}")
    if self.transformer_dim % self.transformer_heads:
      raise ValueError(
        f"NetworkConfig.transformer_dim={self.transformer_dim} must be divisible by "
        f"transformer_heads={self.transformer_heads}"
      )

  def to_dict(self) -> dict[str, Any]:
    """JSON-friendly dict that rebuilds the config via ``NetworkConfig(**d)``."""
    d = dataclasses.asdict(self)
    for name in _TUPLE_FIELDS:
      d[name] = list(getattr(self, name))
    return d

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "NetworkConfig":
    d = dict(d)
    d.setdefault("normalize_history", False)  # written before the field: raw histories
    if d.get("head") == "flow" and "flow_output" not in d:
      raise ValueError(
        "this flow-head checkpoint predates NetworkConfig.flow_output (and the flow head's "
        "present time features): cfjax cannot rebuild its network; train it again"
      )
    # Written before the field: what those runs did (the run config's before= values; the
    # Gaussian head reads neither).
    d.setdefault("flow_time_input", "position")
    d.setdefault("flow_deterministic", "ode")  # the Euler integral from zero noise
    d.setdefault("flow_time_zero", 0.0)  # no zero-time share
    d.setdefault("flow_time_zero_input", "noise")  # the zero-time share read ε
    for name in _TUPLE_FIELDS:
      if name in d:
        d[name] = tuple(d[name])
    return cls(**d)


# The tuple-valued fields, stored as JSON lists: hidden_sizes, then the vectors (default ()).
_TUPLE_FIELDS = ("hidden_sizes",) + tuple(
  f.name for f in dataclasses.fields(NetworkConfig) if f.default == ()
)


# ----------------------------------------------------------------------------------------
# Encoders and trunks (flax.linen)
# ----------------------------------------------------------------------------------------


def pool_instruction(embeddings: jax.Array, tokens: jax.Array) -> jax.Array:
  """Masked mean of token embeddings over non-pad tokens (id 0 = pad).

  Args:
    embeddings: ``[B, W, E]`` token embeddings.
    tokens: ``[B, W]`` int token ids.

  Returns:
    ``[B, E]``; all-pad instructions pool to zeros.
  """
  mask = (tokens != 0).astype(embeddings.dtype)[..., None]
  count = jnp.maximum(mask.sum(axis=-2), 1.0)
  return (embeddings * mask).sum(axis=-2) / count


class MLP(nn.Module):
  hidden_sizes: tuple[int, ...]
  activation: str
  layer_norm: bool = False

  @nn.compact
  def __call__(self, x):
    act = _ACTIVATIONS[self.activation]
    for i, h in enumerate(self.hidden_sizes):
      x = nn.Dense(h, name=f"dense_{i}", kernel_init=nn.initializers.lecun_uniform())(x)
      if self.layer_norm:
        x = nn.LayerNorm(name=f"ln_{i}")(x)
      x = act(x)
    return x


class StateEncoder(nn.Module):
  """Flattens the decision state (normalised o, h (masked), mask, pooled instruction) to
  ``[B, F]``."""

  config: NetworkConfig
  vocab_size: int

  @nn.compact
  def __call__(self, obs, history, history_mask, instruction):
    hm = history_mask.astype(obs.dtype)
    history = normalization.history_input(self.config, obs, history)
    obs = normalization.normalized_obs(self.config, obs)
    # Padded history entries are zeroed, so their values cannot reach the output.
    hist = (history * hm[..., None]).reshape(history.shape[0], -1)
    emb = nn.Embed(self.vocab_size, self.config.embed_size, name="instruction_embed")(instruction)
    lang = pool_instruction(emb, instruction)
    return jnp.concatenate([obs, hist, hm, lang], axis=-1)


def bounded_log_std(x, lo: float, hi: float):
  """The heads' log-std from an unbounded ``x [...]``: ``lo + (hi - lo)(tanh(x) + 1)/2``."""
  return lo + 0.5 * (hi - lo) * (jnp.tanh(x) + 1.0)


class _TransformerBlock(nn.Module):
  dim: int
  heads: int
  activation: str

  @nn.compact
  def __call__(self, x, attn_mask):
    y = nn.LayerNorm(name="ln_attn")(x)
    y = nn.MultiHeadDotProductAttention(
      num_heads=self.heads, qkv_features=self.dim, out_features=self.dim, name="attn"
    )(y, y, mask=attn_mask)
    x = x + y
    y = nn.LayerNorm(name="ln_mlp")(x)
    y = nn.Dense(4 * self.dim, name="mlp_in")(y)
    y = _ACTIVATIONS[self.activation](y)
    y = nn.Dense(self.dim, name="mlp_out")(y)
    return x + y


class _PolicyModule(nn.Module):
  """``(obs [B,O], history [B,p,A], mask [B,p], tokens [B,W]) -> mean, log_std [B,L,A]``."""

  config: NetworkConfig
  action_size: int
  vocab_size: int

  @nn.compact
  def __call__(self, obs, history, history_mask, instruction):
    cfg = self.config
    L, A = cfg.L, self.action_size
    if cfg.trunk == "mlp":
      x = StateEncoder(cfg, self.vocab_size, name="encoder")(
        obs, history, history_mask, instruction
      )
      x = MLP(cfg.hidden_sizes, cfg.activation, cfg.layer_norm, name="trunk")(x)
      mean = nn.Dense(L * A, name="mean")(x).reshape(-1, L, A)
      raw_log_std = nn.Dense(L * A, name="log_std")(x).reshape(-1, L, A)
    else:
      mean, raw_log_std = self._transformer(obs, history, history_mask, instruction)
    if cfg.squash_mean:
      mean = jnp.tanh(mean)
    log_std = bounded_log_std(raw_log_std, cfg.log_std_min, cfg.log_std_max)
    mean, log_std = normalization.raw_actions(cfg, mean), normalization.raw_log_std(cfg, log_std)
    # Chunk means relative to observed quantities (e.g. the current joint positions, in the
    # action's normalisation): mean[:, :, a] += obs[:, index[a]] where index[a] >= 0.
    return mean + normalization.residual_offset(cfg, obs), log_std

  def _transformer(self, obs, history, history_mask, instruction):
    """Tokens: [context, p history actions, L chunk queries]; outputs read off the queries."""
    cfg = self.config
    B, p = history.shape[0], history.shape[1]
    L, A, D = cfg.L, self.action_size, cfg.transformer_dim
    hm = history_mask.astype(obs.dtype)
    emb = nn.Embed(self.vocab_size, cfg.embed_size, name="instruction_embed")(instruction)
    lang = pool_instruction(emb, instruction)
    context = MLP(cfg.hidden_sizes, cfg.activation, cfg.layer_norm, name="context_mlp")(
      jnp.concatenate([normalization.normalized_obs(cfg, obs), lang], axis=-1)
    )
    context = nn.Dense(D, name="context_proj")(context)[:, None, :]  # [B,1,D]
    hist_pos = self.param("history_pos", nn.initializers.normal(0.02), (max(p, 1), D))[:p]
    history = normalization.history_input(cfg, obs, history)
    hist_tok = nn.Dense(D, name="history_proj")(history * hm[..., None]) + hist_pos
    query_pos = self.param("chunk_pos", nn.initializers.normal(0.02), (L, D))
    queries = jnp.broadcast_to(query_pos, (B, L, D)) + context  # [B,L,D]
    x = jnp.concatenate([context, hist_tok, queries], axis=1)  # [B,1+p+L,D]
    key_valid = jnp.concatenate(
      [jnp.ones((B, 1), bool), history_mask.astype(bool), jnp.ones((B, L), bool)], axis=1
    )
    attn_mask = nn.make_attention_mask(jnp.ones_like(key_valid), key_valid)  # [B,1,N,N]
    for i in range(cfg.transformer_layers):
      x = _TransformerBlock(D, cfg.transformer_heads, cfg.activation, name=f"block_{i}")(
        x, attn_mask
      )
    x = nn.LayerNorm(name="ln_out")(x[:, 1 + p :, :])  # [B,L,D]
    mean = nn.Dense(A, name="mean")(x)
    raw_log_std = nn.Dense(A, name="log_std")(x)
    return mean, raw_log_std


# ----------------------------------------------------------------------------------------
# Public objects
# ----------------------------------------------------------------------------------------


def vocab_size_of(instruction_vocab) -> int:
  if isinstance(instruction_vocab, bool):
    raise ValueError(
      f"instruction_vocab must be an int >= 1 or a sequence of words, got {instruction_vocab!r}"
    )
  if isinstance(instruction_vocab, int):
    size = instruction_vocab
  elif isinstance(instruction_vocab, Sequence) and not isinstance(instruction_vocab, str):
    size = len(instruction_vocab)
  else:
    raise ValueError(
      f"instruction_vocab must be an int >= 1 or a sequence of words, got {instruction_vocab!r}"
    )
  if size < 1:
    raise ValueError(
      f"instruction_vocab must hold at least one token (id 0 = pad), got size {size}"
    )
  return size


def check_size(name, value):
  if isinstance(value, bool) or not isinstance(value, int) or value < 1:
    raise ValueError(f"{name} must be an int >= 1, got {value!r}")


def check_state(obs, history, history_mask, instruction, obs_size, action_size, p):
  chex.assert_rank([obs, history, history_mask, instruction], [2, 3, 2, 2])
  B = obs.shape[0]
  chex.assert_shape(obs, (B, obs_size))
  chex.assert_shape(history, (B, p, action_size))
  chex.assert_shape(history_mask, (B, p))
  chex.assert_shape(instruction, (B, None))


def dummy_state(
  obs_size: int, p: int, action_size: int, batch_size: int = 1, instruction_length: int = 1
):
  """Zero decision-state inputs ``(obs [B, O], history [B, p, A], history_mask [B, p],
  instruction [B, W] int32)``, what the policy and the critics are initialised on."""
  return (
    jnp.zeros((batch_size, obs_size)),
    jnp.zeros((batch_size, p, action_size)),
    jnp.zeros((batch_size, p)),
    jnp.zeros((batch_size, instruction_length), jnp.int32),
  )


@dataclasses.dataclass(frozen=True)
class Policy:
  """Chunked Gaussian policy. Hashable: a valid static jit argument.

  ``apply(params, obs [B, obs], history [B, p, A], history_mask [B, p], instruction [B, W])
  -> (mean [B, L, A], log_std [B, L, A])`` with
  ``log_std`` in ``[config.log_std_min, config.log_std_max]``.
  """

  config: NetworkConfig
  obs_size: int
  action_size: int
  vocab_size: int

  @functools.cached_property
  def module(self) -> nn.Module:
    return _PolicyModule(self.config, self.action_size, self.vocab_size)

  @property
  def chunk_shape(self) -> tuple[int, int]:
    return (self.config.L, self.action_size)

  def dummy_inputs(self, batch_size: int = 1, instruction_length: int = 1):
    """Zero inputs of the right shapes: ``(obs, history, history_mask, instruction)``."""
    return dummy_state(
      self.obs_size, self.config.p, self.action_size, batch_size, instruction_length
    )

  def init(self, key: jax.Array):
    """Returns the parameter pytree (a flax variables dict)."""
    return self.module.init(key, *self.dummy_inputs())

  def apply(self, params, obs, history, history_mask, instruction):
    """``-> (mean [B, L, A], log_std [B, L, A])``; see the class docstring."""
    check_state(
      obs, history, history_mask, instruction, self.obs_size, self.action_size, self.config.p
    )
    return self.module.apply(params, obs, history, history_mask, instruction)

  def draw(self, params, obs, history, history_mask, instruction, key, temperature: float):
    """A raw chunk ``[B, L, A]``: :func:`draw_gaussian` of :meth:`apply`'s output."""
    mean, log_std = self.apply(params, obs, history, history_mask, instruction)
    return draw_gaussian(mean, log_std, key, temperature)


def deterministic(temperature) -> bool:
  """Whether a draw at ``temperature`` is the deterministic one: a Python 0 (a traced value
  never is, so the choice is static)."""
  return isinstance(temperature, (int, float)) and temperature == 0


def draw_gaussian(mean: jax.Array, log_std: jax.Array, key: jax.Array, temperature: float):
  """``mean + temperature · exp(log_std) · ε`` ``[B, L, A]``, ε standard normal from one key
  per chunk (``jax.random.split(key, B)``); ``temperature == 0`` (a Python number) gives the
  mean itself."""
  if deterministic(temperature):
    return mean
  noise = jax.vmap(lambda k: jax.random.normal(k, mean.shape[1:], mean.dtype))(
    jax.random.split(key, mean.shape[0])
  )
  return mean + temperature * jnp.exp(log_std) * noise


def check_normaliser(config: NetworkConfig, obs_size: int, action_size: int) -> None:
  for kind, size in (("obs", obs_size), ("action", action_size)):
    shift = getattr(config, f"{kind}_shift")
    if shift and len(shift) != size:
      raise ValueError(
        f"NetworkConfig.{kind}_shift / {kind}_scale have {len(shift)} entries "
        f"but the {'observation' if kind == 'obs' else 'action'} has {size}"
      )


def make_policy(
  config: NetworkConfig, obs_size: int, action_size: int, instruction_vocab
) -> Policy:
  """Builds the chunked policy.

  Args:
    config: :class:`NetworkConfig`.
    obs_size: observation size.
    action_size: action size ``A``.
    instruction_vocab: vocabulary size (id 0 = pad included) or the vocabulary itself
      (a sequence of words, e.g. ``env.vocab``).
  """
  if not isinstance(config, NetworkConfig):
    raise ValueError(f"config must be a NetworkConfig, got {type(config).__name__}")
  if config.head != "gaussian":
    raise ValueError(
      f"make_policy builds the Gaussian head, got NetworkConfig.head={config.head!r} "
      "(cfjax.heads.make_policy builds every head)"
    )
  check_size("obs_size", obs_size)
  check_size("action_size", action_size)
  check_residual_index(config, obs_size, action_size)
  check_normaliser(config, obs_size, action_size)
  return Policy(config, obs_size, action_size, vocab_size_of(instruction_vocab))


def check_residual_index(config: NetworkConfig, obs_size: int, action_size: int) -> None:
  index = config.residual_obs_index
  if index and (len(index) != action_size or max(index) >= obs_size):
    raise ValueError(
      f"NetworkConfig.residual_obs_index must have one entry per action dim "
      f"({action_size}), each -1 or an observation index < {obs_size}; "
      f"got {index}"
    )


def param_count(params) -> int:
  """Number of scalar parameters in a pytree."""
  return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))
