"""The run configuration: one home for every setting of a cfjax run and its defaults.

:class:`TrainConfig` is the whole run (each field is a ``python -m cfjax.train`` flag);
:data:`PRESETS` size it for a machine; :func:`resolve` applies defaults <- preset <- overrides
as the CLI does. The builders turn it into the components' own configs
(:func:`bc_config`, :func:`awac_config`, :func:`history_config`, :func:`network_config`,
:func:`executors`, :func:`make_env`), and the seed streams (:func:`stream_key`,
:func:`eval_seed`) say which key each stage draws.

The components' own config defaults (``NetworkConfig``, ``BCConfig``, ``make_executor``, ...)
are the paper's or generic ones; the defaults here are cfjax's recommended recipe. The table in
docs/design.md ("Defaults") lists each, its value, and where it differs from the paper.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

import cfjax  # noqa: F401  (XLA flags before jax)

from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import chunking
from cfjax import history as history_lib
from cfjax import losses
from cfjax import video as video_lib
from cfjax import rl_losses
from cfjax import networks
from cfjax import rollouts

if TYPE_CHECKING:
  from cfjax.data import DemoSet

PRESETS_ORDER = ("smoke", "cpu", "gpu")
# Batches split over the data mesh (--devices).
MESH_BATCHES = ("bc_batch", "awac_batch", "num_envs", "eval_envs")
ROLLOUT_LOOPS = ("auto",) + rollouts.LOOPS
EVAL_EXECUTORS = (
  "chunkflow",
  "none",
  "latest",
  "temporal_ensemble",
  "temporal_ensemble_stride",
  "ema",
  "blend_ema",
  "savgol",
  "butterworth",
  "spline",
)
# blend_ema and the causal filters on request (each is one more evaluation).
DEFAULT_EVAL_EXECUTORS = EVAL_EXECUTORS[:6]


def _help(text: str, **kw):
  return dataclasses.field(metadata={"help": text}, **kw)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The whole run's configuration; every field is a CLI flag (``--field-name``)."""

  env: str = _help("environment name (envs.make)", default="arm_insert")
  env_options: str = _help(
    "env config overrides, comma separated NAME=VALUE (envs.make(env, NAME=VALUE, ...); "
    "e.g. obs_noise=0.01,fixture_pos_jitter=0.005; the fields: docs/envs.md)",
    default="",
  )
  seed: int = _help("seed of demonstrations, initialisation and training", default=0)
  preset: str = _help("smoke | cpu | gpu: sets the sizes below unless given", default="cpu")
  out: str = _help("run folder (default runs/<env>-<preset>-s<seed>)", default="")
  resume: bool = _help("continue the run in --out from its last checkpoint", default=False)
  # Chunk geometry and history.
  chunk_len: int = _help("L, chunk length", default=10)
  overlap: int = _help("O, overlap of consecutive chunks (0 <= O < L)", default=8)
  delay: int = _help("d, inference delay in control steps (0 <= d <= min(L-O, O))", default=0)
  history_len: int = _help(
    "p, executed-action history length (the paper's is 4; a BC policy conditioned on its "
    "own executed actions can copy them: measurements in README and docs/design.md §8)",
    default=0,
  )
  blend_against: str = _help(
    "blend the new chunk against the previous 'raw' chunk (the paper's equation) or the "
    "previous 'plan' (which averages every chunk's prediction of a step; measurements in "
    "README and docs/design.md §8)",
    default="plan",
  )
  # Supervised objective.
  bc_loss: str = _help("BC likelihood: nll (Gaussian) or mse (on the mean)", default="nll")
  lambda_tv: float = _help("λ_TV, TV-L1 weight inside a chunk", default=losses.LAMBDA_TV)
  lambda_d2: float = _help("λ_D2, curvature weight inside a chunk", default=losses.LAMBDA_D2)
  lambda_b: float = _help("λ_B, seam (boundary) loss weight", default=losses.LAMBDA_B)
  lambda_prior: float = _help("λ_prior, L1 parameter prior", default=losses.LAMBDA_PRIOR)
  hist_drop: float = _help("q, history entry drop probability", default=0.1)
  hist_noise: float = _help("σ, history Gaussian noise std", default=0.05)
  alpha_max: float = _help("α_max, scheduled-sampling ratio after the ramp", default=0.25)
  alpha_warmup: int = _help("BC steps with α = 0 (default: 20%% of bc_steps)", default=-1)
  alpha_ramp: int = _help("BC steps of the linear α ramp (default: 40%% of bc_steps)", default=-1)
  # Networks.
  hidden: str = _help("hidden sizes of policy and critics, comma separated", default="512,512,512")
  trunk: str = _help("policy trunk: mlp or transformer", default="mlp")
  log_std_min: float = _help(
    "lower bound of the policy's log-std (normalised action units with --normalize)", default=-5.0
  )
  residual_actions: bool = _help(
    "predict joint targets relative to the current joint positions (the env's "
    "residual_obs_index) instead of absolutely",
    default=False,
  )
  normalize: bool = _help(
    "normalise observations and chunk targets with the demonstrations' "
    "per-entry mean and std (fixed, stored with the network config)",
    default=True,
  )
  # Demonstrations.
  demos: str = _help("load demonstrations from this file instead of running the expert", default="")
  num_demos: int = _help("expert episodes to attempt (successes are kept)", default=512)
  demo_batch: int = _help("expert episodes simulated in parallel", default=256)
  demo_action_noise: float = _help(
    "std of noise added to the expert's actions while recording (the recorded labels stay "
    "the expert's clean actions: DART-style corrective demonstrations); 0 = off",
    default=0.0,
  )
  # BC.
  bc_steps: int = _help("BC updates", default=8000)
  bc_batch: int = _help("chunk-window pairs per BC update", default=256)
  bc_lr: float = _help("BC learning rate", default=1e-3)
  ema_decay: float = _help("EMA actor decay (scheduled sampling)", default=0.995)
  # AWAC.
  awac_iters: int = _help("AWAC iterations (rollout + updates); 0 skips AWAC", default=6)
  awac_updates: int = _help("AWAC updates per iteration", default=100)
  awac_batch: int = _help("transitions / chunk windows per AWAC update", default=256)
  actor_lr: float = _help("AWAC actor learning rate", default=1e-4)
  critic_lr: float = _help("AWAC critic learning rate", default=3e-4)
  gamma: float = _help("discount γ", default=0.99)
  expectile: float = _help("τ_e of the expectile value loss", default=0.7)
  temperature: float = _help("τ of the advantage weights", default=1.0 / 3.0)
  w_max: float = _help("clip of the advantage weights", default=20.0)
  beta_kl: float = _help("β, KL(π || π_old) weight", default=0.01)
  lambda_h: float = _help("λ_H, entropy bonus", default=0.0)
  awac_smoothness: bool = _help(
    "keep the continuity and seam terms (λ_TV, λ_D2, λ_B) in AWAC's actor loss; false drops "
    "them from AWAC only (the paper's 'AWAC w/o continuity' row)",
    default=True,
  )
  demo_fraction: float = _help("share of each AWAC batch from the demonstrations", default=0.5)
  awac_log_std_floor: float = _help(
    "AWAC's likelihood and KL read the log-std as max(log_std, this) (normalised action "
    "units), so a BC policy with a tight std does not make log π of blended actions explode",
    default=-2.0,
  )
  awac_likelihood_positions: str = _help(
    "chunk positions of AWAC's weighted log π(ã | s): 'chunk' = all L, each against the "
    "action executed at that time; 'committed' = the S the chunk committed itself (with "
    "O = 8 nothing then holds the positions execution mostly uses; docs/design.md §8)",
    default="chunk",
  )
  replay_episodes: int = _help("online replay capacity in episodes", default=1024)
  num_envs: int = _help("parallel envs of each AWAC rollout", default=64)
  awac_noise_scale: float = _help(
    "AWAC rollouts execute mean + scale * std * noise (1 = the policy's own Gaussian; the BC "
    "policy's std is wide where the demos vary, e.g. the gripper's timing, and sampling it "
    "at full width wrecks most episodes)",
    default=0.3,
  )
  rollout_loop: str = _help(
    "rollout loop of demos, AWAC and evaluation (cfjax.rollouts): 'auto' = 'host' on a CPU "
    "backend (a Python loop over one compiled env step, shared by the expert, the AWAC "
    "rollouts and every executor: the least compile time) and 'flat' on GPU/TPU (one "
    "compiled scan per rollout: no host round trip per step); or name one",
    default="auto",
  )
  devices: int = _help(
    "devices of the data mesh (cfjax.distributed): 1 = one device, no mesh; 0 = every "
    "device JAX sees; N = the first N. Env batches, BC and AWAC batches are split over them "
    "(each must divide by N), parameters are replicated",
    default=1,
  )
  distributed: bool = _help(
    "join a multi-process run first (jax.distributed.initialize; coordinator, process "
    "count and id from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID or "
    "Slurm / Open MPI)",
    default=False,
  )
  # Evaluation and bookkeeping.
  eval_envs: int = _help("held-out episodes per executor", default=500)
  eval_executors: str = _help(
    "executors evaluated on the final policy, comma separated, from " + ", ".join(EVAL_EXECUTORS),
    default=",".join(DEFAULT_EVAL_EXECUTORS),
  )
  ema_alpha: float = _help(
    "α of the ema / blend_ema executors (weight on the new action)", default=0.3
  )
  te_m: float = _help("m of temporal ensembling's weights exp(-m i)", default=0.01)
  eval_jitter: float = _help(
    "control-delay jitter of the evaluation, ±ms (cfjax.rollouts; 0 = none)", default=0.0
  )
  eval_delay: int = _help(
    "inference delay d of the evaluated executors in control steps (-1 = the run's --delay; "
    "0 <= d <= min(L-O, O))",
    default=-1,
  )
  video: int = _help(
    "render this many evaluation episodes per evaluated executor into <run>/videos (MuJoCo's "
    "renderer, headless: EGL or OSMesa, checked at start; 0 = none)",
    default=0,
  )
  video_format: str = _help(
    "video file format: auto (mp4 with imageio-ffmpeg, else gif), mp4 or gif", default="auto"
  )
  log_every: int = _help("BC updates per log line / jitted call", default=100)
  ckpt_every: int = _help("BC updates between checkpoints", default=1000)
  keep: int = _help("checkpoints kept per stage", default=3)

  def __post_init__(self):
    _validate(self)

  @property
  def spec(self) -> chunking.ChunkSpec:
    return chunking.ChunkSpec(self.chunk_len, self.overlap, self.delay)

  @property
  def hidden_sizes(self) -> tuple[int, ...]:
    return tuple(int(h) for h in self.hidden.split(","))

  @property
  def eval_executor_names(self) -> tuple[str, ...]:
    return tuple(n.strip() for n in self.eval_executors.split(",") if n.strip())

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)


# Sizes per preset; flags given on the command line win. `cpu` (the defaults) fits this project's
# 2-core CPU in about 10 minutes with C MuJoCo physics; `smoke` is the test suite's end-to-end
# run; `gpu` is for one H100/H200.
PRESETS: dict[str, dict[str, Any]] = {
  "smoke": dict(
    num_demos=48,
    demo_batch=48,
    bc_steps=1000,
    bc_batch=64,
    hidden="128,128",
    awac_iters=1,
    awac_updates=20,
    awac_batch=64,
    num_envs=16,
    replay_episodes=64,
    eval_envs=16,
    log_every=50,
    ckpt_every=150,
  ),
  "cpu": dict(),
  "gpu": dict(
    num_demos=4096,
    demo_batch=4096,
    bc_steps=20000,
    bc_batch=1024,
    awac_iters=5,
    awac_updates=300,
    awac_batch=2048,
    num_envs=4096,
    replay_episodes=16384,
    eval_envs=1024,
    log_every=1000,
    ckpt_every=5000,
  ),
}


# Per-env replacements of a preset's sizes (flags given on the command line still win). A
# chained env's episodes are 250 control steps (arm_chain: 5 subtasks of up to 50), three times
# arm_insert's 80: the `cpu` sizes keep a run within 30 minutes on the 2-core CPU.
ENV_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
  "arm_chain": {
    "smoke": dict(num_demos=8, demo_batch=8, eval_envs=4, num_envs=4, replay_episodes=8),
    "cpu": dict(
      num_demos=192,
      demo_batch=96,
      awac_iters=1,
      num_envs=32,
      replay_episodes=64,
      eval_envs=64,
      eval_executors="chunkflow,none,latest,temporal_ensemble",
    ),
    "gpu": dict(eval_executors="chunkflow,none,latest,temporal_ensemble"),
  },
}


def preset_values(preset: str, env: str) -> dict[str, Any]:
  """The sizes preset ``preset`` gives env ``env``: :data:`PRESETS` <- :data:`ENV_PRESETS`."""
  if preset not in PRESETS:
    raise ValueError(f"preset must be one of {PRESETS_ORDER}, got {preset!r}")
  return {**PRESETS[preset], **ENV_PRESETS.get(env, {}).get(preset, {})}


# Allowed range of every float flag: (low, high, low_open, high_open); None = unbounded.
FLOAT_RANGES: dict[str, tuple[float | None, float | None, bool, bool]] = {
  "lambda_tv": (0, None, False, False),
  "lambda_d2": (0, None, False, False),
  "lambda_b": (0, None, False, False),
  "lambda_prior": (0, None, False, False),
  "hist_drop": (0, 1, False, False),
  "hist_noise": (0, None, False, False),
  "alpha_max": (0, 1, False, False),
  "log_std_min": (None, None, False, False),
  "demo_action_noise": (0, None, False, False),
  "bc_lr": (0, None, True, False),
  "ema_decay": (0, 1, False, True),
  "actor_lr": (0, None, True, False),
  "critic_lr": (0, None, True, False),
  "gamma": (0, 1, False, False),
  "expectile": (0, 1, True, True),
  "temperature": (0, None, True, False),
  "w_max": (1, None, False, False),
  "eval_jitter": (0, None, False, False),
  "beta_kl": (0, None, False, False),
  "lambda_h": (0, None, False, False),
  "demo_fraction": (0, 1, False, False),
  "awac_log_std_floor": (None, None, False, False),
  "awac_noise_scale": (0, None, False, False),
  "ema_alpha": (0, 1, True, False),
  "te_m": (0, None, False, False),
}


def _range_text(low, high, low_open, high_open) -> str:
  if low is None and high is None:
    return "a finite number"
  if high is None:
    return f"a finite number {'>' if low_open else '>='} {low}"
  return f"a finite number in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"


def _check_floats(c: TrainConfig) -> None:
  """Every float flag is finite and inside its :data:`FLOAT_RANGES` range (at parse time, so a
  NaN never reaches a later stage)."""
  for field in dataclasses.fields(c):
    if field.type not in ("float", float):
      continue
    value = getattr(c, field.name)
    low, high, low_open, high_open = FLOAT_RANGES[field.name]
    ok = (
      isinstance(value, (int, float))
      and not isinstance(value, bool)
      and math.isfinite(value)
      and (low is None or (value > low if low_open else value >= low))
      and (high is None or (value < high if high_open else value <= high))
    )
    if not ok:
      raise ValueError(
        f"--{field.name.replace('_', '-')} must be "
        f"{_range_text(low, high, low_open, high_open)}, got {value!r}"
      )


def _validate(c: TrainConfig) -> None:
  _check_floats(c)
  if c.preset not in PRESETS:
    raise ValueError(f"--preset must be one of {PRESETS_ORDER}, got {c.preset!r}")
  try:
    _ = c.spec
  except ValueError as e:
    raise ValueError(f"bad chunk geometry (--chunk-len/--overlap/--delay): {e}") from None
  if c.blend_against not in ("raw", "plan"):
    raise ValueError(f"--blend-against must be 'raw' or 'plan', got {c.blend_against!r}")
  try:
    sizes = c.hidden_sizes
  except ValueError:
    sizes = ()
  if not sizes or min(sizes) < 1:
    raise ValueError(f"--hidden must be comma-separated positive ints, got {c.hidden!r}")
  positive = (
    "num_demos",
    "demo_batch",
    "bc_steps",
    "bc_batch",
    "awac_updates",
    "awac_batch",
    "replay_episodes",
    "num_envs",
    "eval_envs",
    "log_every",
    "ckpt_every",
    "keep",
  )
  for name in positive:
    value = getattr(c, name)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
      raise ValueError(f"--{name.replace('_', '-')} must be an int >= 1, got {value!r}")
  if isinstance(c.video, bool) or not isinstance(c.video, int) or c.video < 0:
    raise ValueError(f"--video must be an int >= 0 (episodes per executor), got {c.video!r}")
  if c.video_format not in video_lib.FORMATS:
    raise ValueError(f"--video-format must be one of {video_lib.FORMATS}, got {c.video_format!r}")
  for name in ("awac_iters", "history_len"):
    if getattr(c, name) < 0:
      raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(c, name)!r}")
  if c.eval_delay >= 0:
    try:
      chunking.ChunkSpec(c.chunk_len, c.overlap, c.eval_delay)
    except ValueError as e:
      raise ValueError(f"--eval-delay={c.eval_delay}: {e}") from None
  elif c.eval_delay != -1:
    raise ValueError(f"--eval-delay must be -1 (the run's --delay) or >= 0, got {c.eval_delay}")
  if c.awac_likelihood_positions not in awac_lib.LIKELIHOOD_POSITIONS:
    raise ValueError(
      f"--awac-likelihood-positions must be one of "
      f"{awac_lib.LIKELIHOOD_POSITIONS}, got {c.awac_likelihood_positions!r}"
    )
  if isinstance(c.devices, bool) or not isinstance(c.devices, int) or c.devices < 0:
    raise ValueError(f"--devices must be an int >= 0 (0 = all), got {c.devices!r}")
  if c.devices > 1:
    for name in MESH_BATCHES:
      if getattr(c, name) % c.devices:
        raise ValueError(
          f"--{name.replace('_', '-')}={getattr(c, name)} does not divide by --devices="
          f"{c.devices}; every batch split over the mesh must be a multiple of it"
        )
  if c.rollout_loop not in ROLLOUT_LOOPS:
    raise ValueError(f"--rollout-loop must be one of {ROLLOUT_LOOPS}, got {c.rollout_loop!r}")
  names = c.eval_executor_names
  unknown = [n for n in names if n not in EVAL_EXECUTORS]
  if not names or unknown or "chunkflow" not in names:
    raise ValueError(
      f"--eval-executors must list names from {EVAL_EXECUTORS} including "
      f"chunkflow, got {c.eval_executors!r}"
    )
  if c.env_options:
    env_options(c)  # the syntax here; names and values against the env's config: check_env
  # The component configs validate the rest (λs, rates, τs, log-std) with their own messages.
  bc_config(c)
  awac_config(c)
  network_config(c)


def history_config(c: TrainConfig) -> history_lib.HistoryConfig:
  warmup = c.alpha_warmup if c.alpha_warmup >= 0 else c.bc_steps // 5
  ramp = c.alpha_ramp if c.alpha_ramp >= 0 else (2 * c.bc_steps) // 5
  return history_lib.HistoryConfig(
    q=c.hist_drop, sigma=c.hist_noise, alpha_max=c.alpha_max, warmup_steps=warmup, ramp_steps=ramp
  )


def bc_config(c: TrainConfig) -> bc_lib.BCConfig:
  loss = losses.SupervisedLossConfig(
    bc_kind=c.bc_loss, lambda_tv=c.lambda_tv, lambda_d2=c.lambda_d2, lambda_b=c.lambda_b
  )
  return bc_lib.BCConfig(
    batch_size=c.bc_batch,
    learning_rate=c.bc_lr,
    ema_decay=c.ema_decay,
    lambda_prior=c.lambda_prior,
    updates_per_call=c.log_every,
    loss=loss,
    history=history_config(c),
  )


def awac_config(c: TrainConfig) -> awac_lib.AWACConfig:
  smooth = 1.0 if c.awac_smoothness else 0.0
  loss = rl_losses.AWACLossConfig(
    temperature=c.temperature,
    w_max=c.w_max,
    lambda_tv=smooth * c.lambda_tv,
    lambda_d2=smooth * c.lambda_d2,
    lambda_b=smooth * c.lambda_b,
    beta_kl=c.beta_kl,
    lambda_h=c.lambda_h,
    expectile=c.expectile,
    discount=c.gamma,
  )
  return awac_lib.AWACConfig(
    batch_size=c.awac_batch,
    actor_lr=c.actor_lr,
    critic_lr=c.critic_lr,
    demo_fraction=c.demo_fraction,
    updates_per_call=c.awac_updates,
    lambda_prior=c.lambda_prior,
    log_std_floor=c.awac_log_std_floor,
    likelihood_positions=c.awac_likelihood_positions,
    loss=loss,
  )


def rollout_loop(c: TrainConfig, backend: str | None = None) -> str:
  """The rollout loop the run uses: ``--rollout-loop``, with ``auto`` resolved by the JAX
  backend (``host`` on CPU, ``flat`` elsewhere)."""
  if c.rollout_loop != "auto":
    return c.rollout_loop
  if backend is None:
    import jax  # pylint: disable=import-outside-toplevel

    backend = jax.default_backend()
  return "host" if backend == "cpu" else "flat"


def network_config(
  c: TrainConfig, demos: DemoSet | None = None, env: Any = None
) -> networks.NetworkConfig:
  """The networks of the run.

  With ``--residual-actions`` (needs ``env``) the chunk means are relative to the observed
  joint positions (``env.residual_obs_index``). With ``--normalize`` (and ``demos``) the
  observation and action normalisers come from the demonstrations' valid steps; the action's
  from the policy's targets (relative ones with ``--residual-actions``).
  """
  extra: dict[str, Any] = {}
  if c.residual_actions and env is not None:
    index = getattr(env, "residual_obs_index", None)
    if index is None:
      raise ValueError(f"--residual-actions: env {c.env!r} has no residual_obs_index")
    extra["residual_obs_index"] = tuple(index)
  if c.normalize and demos is not None:
    valid = np.arange(demos.max_steps)[None, :] < np.asarray(demos.length)[:, None]
    obs, targets = np.asarray(demos.obs), np.array(demos.actions)
    for a, i in enumerate(extra.get("residual_obs_index", ())):
      if i >= 0:
        targets[..., a] -= obs[..., i]
    extra.update(networks.obs_normalizer(obs, valid))
    extra.update(networks.action_normalizer(targets, valid))
  return networks.NetworkConfig(
    L=c.chunk_len,
    p=c.history_len,
    hidden_sizes=c.hidden_sizes,
    trunk=c.trunk,
    log_std_min=c.log_std_min,
    **extra,
  )


def executors(
  c: TrainConfig, names: Sequence[str] | None = None, delay: int | None = None
) -> dict[str, chunking.Executor]:
  """ChunkFlow's executor and the baselines on the run's policy (same L), by short name.

  ``chunkflow`` is ``blend`` on the run's geometry; ``none`` runs the same policy with O = 0
  (raw chunks back to back, one query every L steps); ``temporal_ensemble`` queries every
  control step (ACT), ``temporal_ensemble_stride`` every S steps (chunkflow's query rate);
  ``savgol``, ``butterworth`` and ``spline`` run the ``latest`` stream through a causal filter
  online (``cfjax.filters.causal_filter`` at the env's control rate, the designs' defaults);
  the others use the run's geometry. ``delay``: the executors' inference delay d (default
  ``--eval-delay``, else the run's ``--delay``; ``none`` keeps d = 0, as O = 0 requires).
  """
  from cfjax import filters  # pylint: disable=import-outside-toplevel

  if delay is None:
    delay = evaluated_delay(c)
  try:
    spec = chunking.ChunkSpec(c.chunk_len, c.overlap, delay)
  except ValueError as e:
    raise ValueError(f"--eval-delay={delay}: {e}") from None
  no_overlap = chunking.ChunkSpec(c.chunk_len, 0, 0)

  def filtered(name):
    return chunking.make_executor(
      "latest", spec, post_filter=filters.causal_filter(name, control_hz=_control_hz(c))
    )

  makers = {
    "chunkflow": lambda: chunking.make_executor("blend", spec, blend_against=c.blend_against),
    "none": lambda: chunking.make_executor("none", no_overlap),
    "latest": lambda: chunking.make_executor("latest", spec),
    "temporal_ensemble": lambda: chunking.make_executor("temporal_ensemble", spec, m=c.te_m),
    "temporal_ensemble_stride": lambda: chunking.make_executor(
      "temporal_ensemble", spec, m=c.te_m, query_every="stride"
    ),
    "ema": lambda: chunking.make_executor("ema", spec, alpha=c.ema_alpha),
    "blend_ema": lambda: chunking.make_executor(
      "blend_ema", spec, alpha=c.ema_alpha, blend_against=c.blend_against
    ),
    **{name: (lambda name=name: filtered(name)) for name in ("savgol", "butterworth", "spline")},
  }
  names = c.eval_executor_names if names is None else tuple(names)
  unknown = [n for n in names if n not in makers]
  if unknown:
    raise ValueError(f"unknown executor name(s) {unknown}; choose from {EVAL_EXECUTORS}")
  return {name: makers[name]() for name in names}


def evaluated_delay(c: TrainConfig) -> int:
  """The inference delay the evaluation runs at: ``--eval-delay``, else the run's ``--delay``."""
  return c.eval_delay if c.eval_delay >= 0 else c.delay


def _control_hz(c: TrainConfig) -> float:
  """The env's control rate (its config with ``--env-options``; no model is built)."""
  import envs  # pylint: disable=import-outside-toplevel

  return float(envs.config_with(c.env, **env_options(c)).control_hz)


# ----------------------------------------------------------------------------------------------
# Seed streams: which key each stage draws from the run's seed.

# fold_in(PRNGKey(seed), STREAMS[name]); the numbers are fixed (changing one changes every run).
STREAMS = {"demos": 1, "bc_init": 2, "bc": 3, "awac": 4}
# Evaluation runs on seed + EVAL_SEED_OFFSET (cfjax.evaluation.eval_keys derives its episodes),
# disjoint from every training stream and the same for every executor.
EVAL_SEED_OFFSET = 1_000_003


def stream_key(seed: int, name: str):
  """The PRNG key of stream ``name`` (:data:`STREAMS`) of a run with seed ``seed``."""
  import jax  # pylint: disable=import-outside-toplevel

  if name not in STREAMS:
    raise ValueError(f"unknown seed stream {name!r}; streams: {', '.join(STREAMS)}")
  return jax.random.fold_in(jax.random.PRNGKey(seed), STREAMS[name])


def eval_seed(seed: int) -> int:
  """The evaluation seed of a run with training seed ``seed`` (held-out episodes)."""
  return int(seed) + EVAL_SEED_OFFSET


# ----------------------------------------------------------------------------------------------
# Building a config the way the CLI does, and the env of a run.

# Flags that may change on --resume (what is evaluated and how it is logged or run, not what is
# trained); the new values are stored in config.json and the change in provenance.json.
RESUME_MAY_CHANGE = (
  "video",
  "video_format",
  "eval_jitter",
  "eval_delay",
  "eval_envs",
  "eval_executors",
  "ema_alpha",
  "te_m",
  "log_every",
  "ckpt_every",
  "keep",
  "rollout_loop",
  "devices",
  "distributed",
)
# Flags that locate or start the run rather than configure it.
RUN_LOCATION = ("out", "resume")


def resolve(preset: str = "cpu", **overrides) -> TrainConfig:
  """``TrainConfig``: defaults <- :func:`preset_values` of ``preset`` and the env <-
  ``overrides`` (what the CLI builds from ``--preset=preset`` and the flags given). Unknown
  names are refused, naming them."""
  values = preset_values(preset, overrides.get("env", TrainConfig.env))
  names = {f.name for f in dataclasses.fields(TrainConfig)}
  unknown = sorted(set(overrides) - names)
  if unknown:
    raise ValueError(f"unknown TrainConfig field(s) {unknown}; fields: {sorted(names)}")
  return TrainConfig(**{**values, **overrides, "preset": preset})


def env_options(c: TrainConfig) -> dict[str, Any]:
  """``--env-options`` as keyword arguments of ``envs.make``."""
  import envs  # pylint: disable=import-outside-toplevel

  try:
    return envs.parse_options(c.env_options)
  except ValueError as e:
    raise ValueError(f"--env-options: {e}") from None


def with_resolved_physics(c: TrainConfig, platform: str | None = None) -> TrainConfig:
  """``c`` with ``--env-options`` naming the physics backend the run uses: ``physics=auto``
  (or no ``physics``) resolved on this machine's JAX backend (``platform``, default
  ``jax.default_backend()``; :func:`envs.host_physics.resolve`), the other options as given.
  A new run stores this in config.json, so that its resume steps the same physics wherever it
  runs."""
  from envs import host_physics  # pylint: disable=import-outside-toplevel

  return _with_physics(
    c, host_physics.resolve(str(env_options(c).get("physics", "auto")), platform)
  )


def with_stored_physics(c: TrainConfig) -> TrainConfig:
  """A stored run's config with its physics named: a config.json whose ``env_options`` name no
  ``physics`` was written before cfjax had a C MuJoCo backend, so that run stepped MJX."""
  return c if "physics" in env_options(c) else _with_physics(c, "mjx")


def _with_physics(c: TrainConfig, physics: str) -> TrainConfig:
  """``c`` with its ``--env-options``' physics item (if any) replaced by ``physics=PHYSICS``
  at the end, the other items as given."""
  items = [
    item for item in envs_split(c.env_options) if item.partition("=")[0].strip() != "physics"
  ]
  return dataclasses.replace(c, env_options=",".join(items + [f"physics={physics}"]))


def envs_split(text: str) -> list[str]:
  """The items of an ``--env-options`` text (:func:`envs.split_options`)."""
  import envs  # pylint: disable=import-outside-toplevel

  return envs.split_options(text)


def check_env(c: TrainConfig) -> None:
  """Refuses an unknown ``--env`` or ``--env-options`` the env's config does not accept,
  naming them, without building the env."""
  import envs  # pylint: disable=import-outside-toplevel

  if c.env not in envs.registered():
    raise ValueError(
      f"--env={c.env!r} is not a registered env; choose one of {', '.join(envs.registered())}"
    )
  try:
    envs.config_with(c.env, **env_options(c))
  except (TypeError, ValueError) as e:
    raise ValueError(f"--env-options={c.env_options!r}: {e}") from None


def make_env(c: TrainConfig, **extra):
  """The run's env: ``envs.make(c.env, **env_options(c), **extra)`` (``extra`` wins)."""
  import envs  # pylint: disable=import-outside-toplevel

  return envs.make(c.env, **{**env_options(c), **extra})


def flag(name: str) -> str:
  """The CLI flag of field ``name``: ``--name-with-dashes``."""
  return "--" + name.replace("_", "-")


def parse_bool(text: str) -> bool:
  """A boolean flag value: 1/true/yes/on or 0/false/no/off (any case)."""
  low = text.lower()
  if low in ("1", "true", "yes", "on"):
    return True
  if low in ("0", "false", "no", "off"):
    return False
  raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


# ----------------------------------------------------------------------------------------------
# The defaults table (docs/design.md §9): each default, the paper's value, the component's own.

# What the paper states for a field ("not stated" where it gives no value); fields that are
# sizes or bookkeeping have none.
PAPER_VALUES = {
  "chunk_len": "10",
  "overlap": "8",
  "delay": "0 (main results)",
  "history_len": "4",
  "blend_against": "raw (its blend equation)",
  "bc_loss": "not stated",
  "lambda_tv": "0.005",
  "lambda_d2": "0.005",
  "lambda_b": "0.03",
  "lambda_prior": "0.0002",
  "hist_drop": "not stated",
  "hist_noise": "not stated",
  "alpha_max": "not stated",
  "gamma": "not stated",
  "expectile": "not stated",
  "temperature": "not stated",
  "w_max": "not stated",
  "beta_kl": "not stated",
  "lambda_h": "not stated",
  "ema_alpha": "0.3 (also 0.1)",
}
# Why cfjax's recipe departs from the paper (or from the component's default).
NOTES = {
  "history_len": "a BC policy fed its own executed actions learns to copy them; §8",
  "blend_against": "the plan averages every chunk's prediction of a step; §8",
  "te_m": "ACT's value",
  "log_std_min": "with --normalize: normalised action units",
  "awac_log_std_floor": "log π of blended actions stays bounded; §8",
  "awac_likelihood_positions": "§8 (where the actor asks the critic)",
  "awac_noise_scale": "sampling the BC policy's full std wrecks most rollouts",
  "w_max": "a tighter clip than the component's; not separately measured",
  "bc_lr": "not separately measured",
  "rollout_loop": "host on CPU, flat on GPU/TPU",
}


def _component_defaults() -> dict[str, str]:
  """``{field: "Component.name = value"}`` where a component config has its own default."""
  net, bc, awac, hist = (
    networks.NetworkConfig(L=10),
    bc_lib.BCConfig(),
    awac_lib.AWACConfig(),
    history_lib.HistoryConfig(),
  )
  loss = awac.loss
  pairs = {
    "history_len": ("NetworkConfig.p", net.p),
    "hidden": ("NetworkConfig.hidden_sizes", ",".join(map(str, net.hidden_sizes))),
    "trunk": ("NetworkConfig.trunk", net.trunk),
    "log_std_min": ("NetworkConfig.log_std_min", net.log_std_min),
    "blend_against": ("make_executor('blend')", "raw"),
    "bc_batch": ("BCConfig.batch_size", bc.batch_size),
    "bc_lr": ("BCConfig.learning_rate", bc.learning_rate),
    "ema_decay": ("BCConfig.ema_decay", bc.ema_decay),
    "hist_drop": ("HistoryConfig.q", hist.q),
    "hist_noise": ("HistoryConfig.sigma", hist.sigma),
    "alpha_max": ("HistoryConfig.alpha_max", hist.alpha_max),
    "awac_batch": ("AWACConfig.batch_size", awac.batch_size),
    "actor_lr": ("AWACConfig.actor_lr", awac.actor_lr),
    "critic_lr": ("AWACConfig.critic_lr", awac.critic_lr),
    "demo_fraction": ("AWACConfig.demo_fraction", awac.demo_fraction),
    "awac_log_std_floor": ("AWACConfig.log_std_floor", awac.log_std_floor),
    "awac_likelihood_positions": ("AWACConfig.likelihood_positions", awac.likelihood_positions),
    "w_max": ("AWACLossConfig.w_max", loss.w_max),
    "temperature": ("AWACLossConfig.temperature", loss.temperature),
    "beta_kl": ("AWACLossConfig.beta_kl", loss.beta_kl),
    "lambda_h": ("AWACLossConfig.lambda_h", loss.lambda_h),
    "expectile": ("AWACLossConfig.expectile", loss.expectile),
    "gamma": ("AWACLossConfig.discount", loss.discount),
  }
  return {field: f"{where} = {_cell(value)}" for field, (where, value) in pairs.items()}


def _cell(value) -> str:
  if isinstance(value, float):
    return f"{value:.6g}"
  return str(value) if value != "" else "(empty)"


def defaults_table() -> str:
  """The Markdown table of every :class:`TrainConfig` default (docs/design.md §9 is this
  text; ``python -m cfjax.config`` prints it): value, presets that change it, the paper's
  value, the component's own default where one exists, and why they differ."""
  base, component = TrainConfig(), _component_defaults()
  lines = [
    "| flag | cfjax default | presets | paper | component default | note |",
    "|---|---|---|---|---|---|",
  ]
  for field in dataclasses.fields(TrainConfig):
    value = getattr(base, field.name)
    presets = ", ".join(
      [f"{p}: {_cell(PRESETS[p][field.name])}" for p in PRESETS_ORDER if field.name in PRESETS[p]]
      + [
        f"{env} {p}: {_cell(sizes[p][field.name])}"
        for env, sizes in ENV_PRESETS.items()
        for p in PRESETS_ORDER
        if field.name in sizes.get(p, {})
      ]
    )
    lines.append(
      f"| `{flag(field.name)}` | {_cell(value)} | {presets} | "
      f"{PAPER_VALUES.get(field.name, '')} | {component.get(field.name, '')} | "
      f"{NOTES.get(field.name, '')} |"
    )
  return "\n".join(lines)


if __name__ == "__main__":
  print(defaults_table())
