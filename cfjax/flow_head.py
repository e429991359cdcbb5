"""The flow-matching chunk head (docs/design.md §10): ``π(c | o, h, l)`` as a flow over the
normalised chunk, drawn by K Euler steps from keyed noise (:mod:`cfjax.flow`).

The network reads the same decision state as the Gaussian head (the
:class:`cfjax.networks.StateEncoder` of observation, history and instruction) together with
the noisy chunk ``x_t [B, L, A]`` and the flow time ``t [B]`` or ``[B, L]`` (per-position
times: training-time RTC) as :func:`time_input`, through an MLP trunk. It outputs
the clean chunk ``ĉ`` and a log-std per entry (``flow_output="clean"``, the default; the
velocity is ``(ĉ - x_t)/(1 - t)``) or the velocity itself (``"velocity"``). Its data space is
the chunk in the policy's normalised action units, relative to the residual offset
(:func:`cfjax.normalization.normalized_history`, the map the history uses), so the noise
``ε ~ N(0, I)`` matches the demonstrations' per-dimension spread.
"""

from __future__ import annotations

import dataclasses
import functools

from cfjax import _platform  # noqa: F401  (XLA flags before jax)

import flax.linen as nn
import jax
import jax.numpy as jnp

from cfjax import flow, networks, normalization


TIME_PERIODS = (4e-3, 4.0)  # shortest and longest period of the time features (π0's)


def time_features(t: jax.Array, size: int, shortest: float = TIME_PERIODS[0]) -> jax.Array:
  """Sinusoidal features of flow times ``t [...]`` in [0, 1]: ``[..., size]`` (``size`` even),
  sines and cosines of ``2π t / period`` at ``size/2`` periods spaced geometrically from
  :data:`TIME_PERIODS`' longest (4, a slow ramp over [0, 1]) down to ``shortest`` (default
  π0's 4e-3, a quarter of the finest Euler step of K = 64)."""
  if size < 2 or size % 2:
    raise ValueError(f"time_features: size must be an even int >= 2, got {size!r}")
  longest = TIME_PERIODS[1]
  fraction = jnp.linspace(0.0, 1.0, size // 2, dtype=jnp.float32)
  periods = longest * (shortest / longest) ** fraction
  angles = jnp.asarray(t, jnp.float32)[..., None] * (2.0 * jnp.pi / periods)
  return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def time_input(t: jax.Array, L: int, size: int, mode: str, flow_steps: int) -> jax.Array:
  """The network's flow-time input ``[B, F]`` from times ``t [B]`` (one per chunk) or ``[B,
  L]`` (one per position: training-time RTC's clean prefix at t = 1).

  ``mode="chunk"``: :func:`time_features` of the chunk's flow time (the smallest of its
  positions', the time of its noisy part), periods down to the Euler step ``1 / flow_steps``
  (the sampler asks for no time between grid points, and under t ~ U[0, 1] a faster feature
  takes effectively random values: input noise), and each position's offset from it (zero
  but for a clean prefix); ``F = size + L``. ``mode="position"`` (flow checkpoints from before
  the mode): the features of each position's time, periods down to 4e-3; ``F = L · size``.
  """
  B = t.shape[0]
  t = jnp.broadcast_to(t[:, None] if t.ndim == 1 else t, (B, L))
  if mode == "position":
    return time_features(t, size).reshape(B, -1)
  chunk_t = jnp.min(t, axis=1)
  features = time_features(chunk_t, size, shortest=1.0 / flow_steps)
  return jnp.concatenate([features, t - chunk_t[:, None]], axis=-1)


class _FlowModule(nn.Module):
  """``(obs, history, mask, tokens, x_t [B, L, A], t [B] | [B, L]) -> (out, raw_log_std)``,
  each ``[B, L, A]``: the network's output (``config.flow_output``: the clean chunk or the
  velocity) and, for ``"clean"``, the unbounded log-std of its error (None for
  ``"velocity"``)."""

  config: networks.NetworkConfig
  action_size: int
  vocab_size: int

  @nn.compact
  def __call__(self, obs, history, history_mask, instruction, x_t, t):
    cfg = self.config
    B, L, A = x_t.shape
    state = networks.StateEncoder(cfg, self.vocab_size, name="encoder")(
      obs, history, history_mask, instruction
    )
    time = time_input(t, L, cfg.embed_size, cfg.flow_time_input, cfg.flow_steps)
    mlp = functools.partial(networks.MLP, cfg.hidden_sizes, cfg.activation, cfg.layer_norm)
    if cfg.flow_trunk == "joint":
      x = mlp(name="trunk")(jnp.concatenate([state, x_t.reshape(B, L * A), time], axis=-1))
      out = nn.Dense(L * A, name=cfg.flow_output)(x)
    else:  # residual: a state-only chunk, corrected from the noisy chunk and the flow time
      features = mlp(name="trunk")(state)
      base = nn.Dense(L * A, name=f"{cfg.flow_output}_base")(features)
      x = jnp.concatenate([features, x_t.reshape(B, L * A), time], axis=-1)
      x = mlp(name="denoiser")(x)
      out = base + nn.Dense(L * A, name=cfg.flow_output)(x)
    out = out.reshape(B, L, A)
    if cfg.flow_output == "velocity":
      return out, None
    return out, nn.Dense(L * A, name="log_std")(x).reshape(B, L, A)


@dataclasses.dataclass(frozen=True)
class FlowPolicy:
  """Chunked flow-matching policy. Hashable: a valid static jit argument.

  ``velocity(params, obs [B, O], history [B, p, A], history_mask [B, p], instruction [B, W],
  x_t [B, L, A], t [B] | [B, L]) -> [B, L, A]`` in normalised units; ``draw(...)`` a raw chunk.
  """

  config: networks.NetworkConfig
  obs_size: int
  action_size: int
  vocab_size: int

  @functools.cached_property
  def module(self) -> nn.Module:
    return _FlowModule(self.config, self.action_size, self.vocab_size)

  @property
  def chunk_shape(self) -> tuple[int, int]:
    return (self.config.L, self.action_size)

  def dummy_inputs(self, batch_size: int = 1, instruction_length: int = 1):
    """Zero decision-state inputs ``(obs, history, history_mask, instruction)``."""
    return networks.dummy_state(
      self.obs_size, self.config.p, self.action_size, batch_size, instruction_length
    )

  def init(self, key: jax.Array):
    """The parameter pytree (a flax variables dict)."""
    x_t = jnp.zeros((1, *self.chunk_shape))
    return self.module.init(key, *self.dummy_inputs(), x_t, jnp.zeros((1,)))

  def denoise(self, params, obs, history, history_mask, instruction, x_t, t):
    """``(ĉ, log_std)``, each ``[B, L, A]`` in normalised units: the clean-chunk estimate at
    ``x_t`` and flow time ``t`` (:func:`cfjax.flow.clean_estimate` of the velocity for
    ``flow_output="velocity"``, whose ``log_std`` is None) and the log-std of its error,
    bounded to ``[log_std_min, log_std_max]`` as the Gaussian head's."""
    out, raw_log_std = self._apply(params, obs, history, history_mask, instruction, x_t, t)
    if raw_log_std is None:
      return flow.clean_estimate(x_t, out, t), None
    cfg = self.config
    return out, networks.bounded_log_std(raw_log_std, cfg.log_std_min, cfg.log_std_max)

  def velocity(self, params, obs, history, history_mask, instruction, x_t, t):
    """The velocity ``[B, L, A]`` at ``x_t`` and flow time ``t`` (normalised units): the
    network's own for ``flow_output="velocity"``, else ``(ĉ - x_t) / (1 - t)``
    (:func:`cfjax.flow.velocity_of_clean`)."""
    if self.config.flow_output == "velocity":
      return self._apply(params, obs, history, history_mask, instruction, x_t, t)[0]
    clean, _ = self.denoise(params, obs, history, history_mask, instruction, x_t, t)
    return flow.velocity_of_clean(x_t, clean, t)

  def _apply(self, params, obs, history, history_mask, instruction, x_t, t):
    """The network's ``(out, raw_log_std)`` (:class:`_FlowModule`) on a checked state."""
    networks.check_state(
      obs, history, history_mask, instruction, self.obs_size, self.action_size, self.config.p
    )
    return self.module.apply(params, obs, history, history_mask, instruction, x_t, t)

  def normalized_chunk(self, obs, chunk):
    """A raw chunk ``[B, L, A]`` in the head's data space (normalised, relative)."""
    return normalization.normalized_history(self.config, obs, chunk)

  def raw_chunk(self, obs, z):
    """The inverse of :meth:`normalized_chunk`."""
    return normalization.raw_history(self.config, obs, z)

  def sample_normalized(self, params, obs, history, history_mask, instruction, noise):
    """``config.flow_steps`` Euler steps from ``noise [B, L, A]``: ``x_1`` normalised."""
    state = (params, obs, history, history_mask, instruction)
    return flow.euler_sample(
      lambda x, t: self.velocity(*state, x, t), noise, self.config.flow_steps
    )

  def mean_normalized(self, params, obs, history, history_mask, instruction):
    """The head's conditional mean chunk ``[B, L, A]`` (normalised): its clean estimate at flow
    time 0 from zero noise. At t = 0 the input ``x_0 = ε`` carries nothing of the chunk, so
    the denoiser's training optimum there is ``E[c | o, h, l]`` whatever ε; ε = 0 is the
    noise's own mean. For ``flow_output="velocity"`` it is ``v(0, 0)``, the same estimate."""
    shape = (obs.shape[0], *self.chunk_shape)
    x_0, t = jnp.zeros(shape, obs.dtype), jnp.zeros(shape[:1], obs.dtype)
    return self.denoise(params, obs, history, history_mask, instruction, x_0, t)[0]

  def _noise(self, obs, key, temperature: float):
    """``temperature · ε [B, L, A]``, one key per chunk (``jax.random.split(key, B)``); zeros
    at ``temperature == 0``."""
    shape = (obs.shape[0], *self.chunk_shape)
    if networks.deterministic(temperature):
      return jnp.zeros(shape, obs.dtype)
    return temperature * jax.vmap(lambda k: jax.random.normal(k, shape[1:], obs.dtype))(
      jax.random.split(key, shape[0])
    )

  def draw(self, params, obs, history, history_mask, instruction, key, temperature: float):
    """A raw chunk ``[B, L, A]`` from noise ``temperature · ε`` (ε standard normal, one key per
    chunk from ``jax.random.split(key, B)``). ``temperature == 0`` gives the one deterministic
    chunk of the state, ``config.flow_deterministic``'s: the conditional mean
    (:meth:`mean_normalized`, ``"mean"``) or the Euler integral from zero noise (``"ode"``)."""
    state = (params, obs, history, history_mask, instruction)
    if networks.deterministic(temperature) and self.config.flow_deterministic == "mean":
      return self.raw_chunk(obs, self.mean_normalized(*state))
    z = self.sample_normalized(*state, self._noise(obs, key, temperature))
    return self.raw_chunk(obs, z)

  def draw_guided(
    self,
    params,
    obs,
    history,
    history_mask,
    instruction,
    key,
    temperature: float,
    target,
    weights,
    max_weight: float,
  ):
    """:meth:`draw` with RTC's guidance (:func:`cfjax.flow.rtc_sample`) toward the raw chunk
    ``target [B, L, A]`` under the soft mask ``weights [B, L]``, clipped at ``max_weight``."""
    state = (params, obs, history, history_mask, instruction)
    z = flow.rtc_sample(
      lambda x, t: self.velocity(*state, x, t),
      self._noise(obs, key, temperature),
      self.normalized_chunk(obs, target),
      weights,
      self.config.flow_steps,
      max_weight,
    )
    return self.raw_chunk(obs, z)

  def draw_prefixed(
    self, params, obs, history, history_mask, instruction, key, temperature, target, d
  ):
    """:meth:`draw` with the raw chunk ``target [B, L, A]``'s first ``d`` positions given clean
    (training-time RTC's inference, :func:`cfjax.flow.prefix_sample`): they come back as
    ``target``'s, and the rest is integrated conditioned on them."""
    state = (params, obs, history, history_mask, instruction)
    z = flow.prefix_sample(
      lambda x, t: self.velocity(*state, x, t),
      self._noise(obs, key, temperature),
      self.normalized_chunk(obs, target),
      d,
      self.config.flow_steps,
    )
    return self.raw_chunk(obs, z)


def training_noise_and_times(
  config: networks.NetworkConfig, key_noise: jax.Array, key_time: jax.Array, z: jax.Array
) -> tuple[jax.Array, jax.Array]:
  """The noise ``ε [B, L, A]`` and flow times ``t [B]`` of the flow head's training pairs for
  the normalised chunks ``z [B, L, A]`` (BC's and AWAC's likelihood, docs/design.md §10): ε
  standard normal from ``key_noise``, ``t`` from :func:`cfjax.flow.sample_times` of ``key_time``
  with the config's distribution and zero-time share. With ``flow_time_zero`` > 0 and
  ``flow_time_zero_input="zero"`` the pairs at t = 0 get ``ε = 0``: they train the estimate
  at the very input :meth:`FlowPolicy.mean_normalized` reads."""
  noise = jax.random.normal(key_noise, z.shape, z.dtype)
  t = flow.sample_times(key_time, z.shape[0], config.flow_time_dist, z.dtype, config.flow_time_zero)
  if config.flow_time_zero > 0 and config.flow_time_zero_input == "zero":
    noise = jnp.where((t == 0.0)[:, None, None], jnp.zeros_like(noise), noise)
  return noise, t


def make_flow_policy(
  config: networks.NetworkConfig, obs_size: int, action_size: int, instruction_vocab
) -> FlowPolicy:
  """Builds the flow head (arguments as :func:`cfjax.networks.make_policy`)."""
  if not isinstance(config, networks.NetworkConfig):
    raise ValueError(f"config must be a NetworkConfig, got {type(config).__name__}")
  if config.head != "flow":
    raise ValueError(f"make_flow_policy needs NetworkConfig.head='flow', got {config.head!r}")
  networks.check_size("obs_size", obs_size)
  networks.check_size("action_size", action_size)
  networks.check_normaliser(config, obs_size, action_size)
  networks.check_residual_index(config, obs_size, action_size)
  return FlowPolicy(config, obs_size, action_size, networks.vocab_size_of(instruction_vocab))
