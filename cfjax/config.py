"""The run configuration: one home for every setting of a cfjax run and its defaults.

:class:`TrainConfig` is the whole run (each field is a ``python -m cfjax.train`` flag);
:data:`PRESETS` size it for a machine; :func:`resolve` applies defaults <- preset <- overrides
as the CLI does. The builders turn it into the components' own configs
(:func:`bc_config`, :func:`awac_config`, :func:`history_config`, :func:`network_config`, from
:mod:`cfjax.components`, re-exported here; the
env: :mod:`cfjax.run_env`; the executors: :func:`cfjax.executors.build`), and :func:`plan`
resolves each stage's part of the run (:class:`cfjax.plan.RunPlan`, with every key).

The components' own config defaults (``NetworkConfig``, ``BCConfig``, ``make_executor``, ...)
are the paper's or generic ones; the defaults here are cfjax's recommended recipe. The table in
docs/design.md ("Defaults") lists each, its value, and where it differs from the paper.
"""

from __future__ import annotations

import dataclasses

from cfjax import awac as awac_lib
from cfjax import chunking
from cfjax.components import (  # noqa: F401  (re-exported: the run's component configs)
  awac_config,
  bc_config,
  history_config,
  network_config,
  rollout_loop,
)
from cfjax import executors as executors_lib
from cfjax import flags
from cfjax import flow
from cfjax import plan as plan_lib
from cfjax import run_env
from cfjax.presets import PRESETS_ORDER, preset_values
from cfjax import losses
from cfjax import video as video_lib
from cfjax import networks
from cfjax import rollouts

# Batches split over the data mesh (--devices).
MESH_BATCHES = ("bc_batch", "awac_batch", "num_envs", "eval_envs")
ROLLOUT_LOOPS = ("auto",) + rollouts.LOOPS


_flag = flags.flag_field


@flags.check_fields
@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The whole run's configuration; every field is a CLI flag (``--field-name``)."""

  env: str = _flag("environment name (envs.make)", "arm_insert")
  env_options: str = _flag(
    "env config overrides, comma separated NAME=VALUE (envs.make(env, NAME=VALUE, ...); "
    "e.g. obs_noise=0.01,fixture_pos_jitter=0.005; the fields: docs/envs.md)",
    "",
  )
  seed: int = _flag("seed of demonstrations, initialisation and training", 0, range=flags.ANY)
  preset: str = _flag(
    "smoke | cpu | gpu: sets the sizes below unless given", "cpu", choices=PRESETS_ORDER
  )
  out: str = _flag("run folder (default runs/<env>-<preset>-s<seed>)", "", resume=flags.LOCATION)
  resume: bool = _flag(
    "continue the run in --out from its last checkpoint", False, resume=flags.LOCATION
  )
  # Chunk geometry and history.
  chunk_len: int = _flag("L, chunk length", 10, range=flags.ANY, paper="10")
  overlap: int = _flag(
    "O, overlap of consecutive chunks (0 <= O < L)", 8, range=flags.ANY, paper="8"
  )
  delay: int = _flag(
    "d, inference delay in control steps (0 <= d <= min(L-O, O))",
    0,
    range=flags.ANY,
    paper="0 (main results)",
  )
  history_len: int = _flag(
    "p, executed-action history length (the paper's is 4; a BC policy conditioned on its "
    "own executed actions can copy them: measurements in README and docs/design.md §8)",
    0,
    range=flags.NON_NEGATIVE,
    paper="4",
    note="a BC policy fed its own executed actions learns to copy them; §8",
  )
  blend_against: str = _flag(
    "blend the new chunk against the previous 'raw' chunk (the paper's equation) or the "
    "previous 'plan' (which averages every chunk's prediction of a step; measurements in "
    "README and docs/design.md §8)",
    "plan",
    paper="raw (its blend equation)",
    note="the plan averages every chunk's prediction of a step; §8",
    choices=chunking.BLEND_AGAINST,
  )
  # Supervised objective.
  bc_loss: str = _flag(
    "BC likelihood of the Gaussian head, in normalised action units: nll, mse (on the mean) or "
    "beta_nll (the NLL weighted by sg(σ^(2β)), Seitzer et al. 2022); the flow head's is "
    "flow matching",
    "beta_nll",
    paper="not stated",
    note="chosen over nll, mse and β = 0.7, 1 on 5 seeds; docs/results.md",
    choices=losses.BC_KINDS,
  )
  bc_beta: float = _flag(
    "β of --bc-loss=beta_nll (0 = the NLL; 1 = the mean gets the squared error's gradient)",
    losses.BETA_NLL_DEFAULT,
    range=flags.UNIT,
    paper="not stated",
    note="Seitzer et al.'s 0.5; measured against 0.7 and 1 in docs/results.md",
  )
  lambda_tv: float = _flag(
    "λ_TV, TV-L1 weight inside a chunk", losses.LAMBDA_TV, range=flags.NON_NEGATIVE, paper="0.005"
  )
  lambda_d2: float = _flag(
    "λ_D2, curvature weight inside a chunk",
    losses.LAMBDA_D2,
    range=flags.NON_NEGATIVE,
    paper="0.005",
  )
  lambda_b: float = _flag(
    "λ_B, seam (boundary) loss weight", losses.LAMBDA_B, range=flags.NON_NEGATIVE, paper="0.03"
  )
  lambda_prior: float = _flag(
    "λ_prior, L1 parameter prior", losses.LAMBDA_PRIOR, range=flags.NON_NEGATIVE, paper="0.0002"
  )
  hist_drop: float = _flag(
    "q, history entry drop probability", 0.1, range=flags.UNIT, paper="not stated"
  )
  hist_noise: float = _flag(
    "σ, history Gaussian noise std", 0.05, range=flags.NON_NEGATIVE, paper="not stated"
  )
  alpha_max: float = _flag(
    "α_max, scheduled-sampling ratio after the ramp", 0.25, range=flags.UNIT, paper="not stated"
  )
  alpha_warmup: int = _flag(
    "BC steps with α = 0 (default: 20%% of bc_steps)",
    -1,
    range=flags.Range(-1),
    hint="-1 = 20% of --bc-steps",
  )
  alpha_ramp: int = _flag(
    "BC steps of the linear α ramp (default: 40%% of bc_steps)",
    -1,
    range=flags.Range(-1),
    hint="-1 = 40% of --bc-steps",
  )
  # Networks.
  hidden: str = _flag("hidden sizes of policy and critics, comma separated", "512,512,512")
  trunk: str = _flag("policy trunk: mlp or transformer", "mlp")
  policy_head: str = _flag(
    "the chunk head: gaussian (a mean and state-dependent std per entry) or flow (flow "
    "matching over the normalised chunk, drawn by --flow-steps Euler steps; BC only for now)",
    "gaussian",
    choices=networks.HEADS,
    since="the flow head",
  )
  flow_steps: int = _flag(
    "Euler steps per chunk of --policy-head=flow",
    10,
    range=flags.AT_LEAST_ONE,
    since="the flow head",
  )
  rtc_train_delay: int = _flag(
    "training-time RTC for --policy-head=flow: each BC window's first d ~ U{0..D} steps are "
    "given clean and left out of the loss (0 = off; evaluate with the rtc_train executor)",
    0,
    range=flags.NON_NEGATIVE,
    since="training-time RTC",
  )
  flow_output: str = _flag(
    "what --policy-head=flow's network outputs: clean (the clean chunk and a log-std per "
    "entry, trained by --bc-loss on it) or velocity (trained by the flow-matching loss)",
    "clean",
    choices=networks.FLOW_OUTPUTS,
    since="the flow head's clean-chunk output",
  )
  flow_trunk: str = _flag(
    "how --policy-head=flow's network reads the noisy chunk: residual (a state-only trunk "
    "gives a chunk, a second MLP corrects it from the noisy chunk and the flow time) or joint "
    "(one MLP over state, noisy chunk and time)",
    "joint",
    choices=networks.FLOW_TRUNKS,
    since="the residual flow trunk",
  )
  flow_time_input: str = _flag(
    "how --policy-head=flow's network reads the flow time: chunk (features of the chunk's "
    "time once, periods down to the Euler step, and each position's offset from it) or "
    "position (features of every position's time, periods down to 4e-3: the earlier input)",
    "chunk",
    choices=networks.FLOW_TIME_INPUTS,
    since="the flow head's chunk-level time input",
    before="position",
  )
  flow_time_dist: str = _flag(
    "the distribution of --policy-head=flow's training flow times t (0 = noise, 1 = chunk): "
    "uniform, or beta (π0's: t = 0.999 (1 - u), u ~ Beta(1.5, 1), more weight on the noisy end)",
    "uniform",
    choices=flow.TIME_DISTS,
    since="the flow head's time distribution",
  )
  flow_time_zero: float = _flag(
    "the share of --policy-head=flow's training flow times set to 0 (pure noise), where the "
    "clean estimate is the conditional mean --flow-deterministic=mean executes; the rest "
    "follow --flow-time-dist",
    0.9,
    range=flags.Range(0, 1, high_open=True),
    since="the flow head's zero-time share",
    before=0.0,
  )
  flow_time_zero_input: str = _flag(
    "the noisy chunk the --flow-time-zero pairs read: zero (x = 0, the input the mean chunk of "
    "--flow-deterministic=mean is computed from) or noise (x = ε, as any pair at flow time 0)",
    "zero",
    choices=networks.FLOW_ZERO_INPUTS,
    since="the zero-time share's zero input",
    before="noise",
  )
  flow_deterministic: str = _flag(
    "the chunk --policy-head=flow executes when drawn deterministically (evaluation, and the "
    "executors but rtc, rtc_train and bid): mean (the clean-chunk estimate at flow time 0 from "
    "zero noise, the head's conditional mean, as the Gaussian head executes its mean; one "
    "network call) or ode (the --flow-steps Euler steps from zero noise: the earlier draw)",
    "mean",
    choices=networks.FLOW_DETERMINISTIC,
    since="the flow head's mean chunk",
    before="ode",
  )
  log_std_min: float = _flag(
    "lower bound of the policy's log-std (normalised action units with --normalize)",
    -5.0,
    range=flags.ANY,
    note="with --normalize: normalised action units",
  )
  residual_actions: bool = _flag(
    "predict joint targets relative to the current joint positions (the env's "
    "residual_obs_index) instead of absolutely",
    False,
  )
  normalize: bool = _flag(
    "normalise observations and chunk targets with the demonstrations' "
    "per-entry mean and std (fixed, stored with the network config)",
    True,
  )
  # Demonstrations.
  demos: str = _flag("load demonstrations from this file instead of running the expert", "")
  num_demos: int = _flag(
    "expert episodes to attempt (successes are kept)", 512, range=flags.AT_LEAST_ONE
  )
  demo_batch: int = _flag("expert episodes simulated in parallel", 256, range=flags.AT_LEAST_ONE)
  demo_action_noise: float = _flag(
    "std of noise added to the expert's actions while recording (the recorded labels stay "
    "the expert's clean actions: DART-style corrective demonstrations); 0 = off",
    0.0,
    range=flags.NON_NEGATIVE,
  )
  # BC.
  bc_steps: int = _flag("BC updates", 8000, range=flags.AT_LEAST_ONE)
  bc_batch: int = _flag("chunk-window pairs per BC update", 256, range=flags.AT_LEAST_ONE)
  bc_lr: float = _flag(
    "BC learning rate", 1e-3, range=flags.POSITIVE, note="not separately measured"
  )
  ema_decay: float = _flag(
    "EMA actor decay (scheduled sampling)", 0.995, range=flags.Range(0, 1, high_open=True)
  )
  # AWAC.
  awac_iters: int = _flag(
    "AWAC iterations (rollout + updates); 0 skips AWAC", 6, range=flags.NON_NEGATIVE
  )
  awac_updates: int = _flag("AWAC updates per iteration", 100, range=flags.AT_LEAST_ONE)
  awac_batch: int = _flag(
    "transitions / chunk windows per AWAC update", 256, range=flags.AT_LEAST_ONE
  )
  actor_lr: float = _flag("AWAC actor learning rate", 1e-4, range=flags.POSITIVE)
  critic_lr: float = _flag("AWAC critic learning rate", 3e-4, range=flags.POSITIVE)
  gamma: float = _flag("discount γ", 0.99, range=flags.UNIT, paper="not stated")
  expectile: float = _flag(
    "τ_e of the expectile value loss", 0.7, range=flags.Range(0, 1, True, True), paper="not stated"
  )
  temperature: float = _flag(
    "τ of the advantage weights", 1.0 / 3.0, range=flags.POSITIVE, paper="not stated"
  )
  w_max: float = _flag(
    "clip of the advantage weights",
    20.0,
    range=flags.AT_LEAST_ONE,
    paper="not stated",
    note="a tighter clip than the component's; not separately measured",
  )
  beta_kl: float = _flag(
    "β, KL(π || π_old) weight", 0.01, range=flags.NON_NEGATIVE, paper="not stated"
  )
  lambda_h: float = _flag("λ_H, entropy bonus", 0.0, range=flags.NON_NEGATIVE, paper="not stated")
  awac_smoothness: bool = _flag(
    "keep the continuity and seam terms (λ_TV, λ_D2, λ_B) in AWAC's actor loss; false drops "
    "them from AWAC only (the paper's 'AWAC w/o continuity' row)",
    True,
  )
  demo_fraction: float = _flag(
    "share of each AWAC batch from the demonstrations", 0.5, range=flags.UNIT
  )
  awac_log_std_floor: float = _flag(
    "AWAC's likelihood and KL read the log-std as max(log_std, this) (normalised action "
    "units), so a BC policy with a tight std does not make log π of blended actions explode",
    -2.0,
    range=flags.ANY,
    note="log π of blended actions stays bounded; §8",
  )
  awac_likelihood_positions: str = _flag(
    "chunk positions of AWAC's weighted log π(ã | s): 'chunk' = all L, each against the "
    "action executed at that time; 'committed' = the S the chunk committed itself (with "
    "O = 8 nothing then holds the positions execution mostly uses; docs/design.md §8)",
    "chunk",
    note="§8 (where the actor asks the critic)",
    choices=awac_lib.LIKELIHOOD_POSITIONS,
  )
  replay_episodes: int = _flag("online replay capacity in episodes", 1024, range=flags.AT_LEAST_ONE)
  num_envs: int = _flag("parallel envs of each AWAC rollout", 64, range=flags.AT_LEAST_ONE)
  awac_noise_scale: float = _flag(
    "AWAC rollouts execute mean + scale * std * noise (1 = the policy's own Gaussian; the BC "
    "policy's std is wide where the demos vary, e.g. the gripper's timing, and sampling it "
    "at full width wrecks most episodes)",
    0.3,
    range=flags.NON_NEGATIVE,
    note="sampling the BC policy's full std wrecks most rollouts",
  )
  rollout_loop: str = _flag(
    "rollout loop of demos, AWAC and evaluation (cfjax.rollouts): 'auto' = 'host' on a CPU "
    "backend (a Python loop over one compiled env step, shared by the expert, the AWAC "
    "rollouts and every executor: the least compile time) and 'flat' on GPU/TPU (one "
    "compiled scan per rollout: no host round trip per step); or name one",
    "auto",
    resume=flags.MAY_CHANGE,
    note="host on CPU, flat on GPU/TPU",
    choices=ROLLOUT_LOOPS,
  )
  devices: int = _flag(
    "devices of the data mesh (cfjax.distributed): 1 = one device, no mesh; 0 = every "
    "device JAX sees; N = the first N. Env batches, BC and AWAC batches are split over them "
    "(each must divide by N), parameters are replicated",
    1,
    range=flags.NON_NEGATIVE,
    resume=flags.MAY_CHANGE,
    hint="0 = all",
  )
  distributed: bool = _flag(
    "join a multi-process run first (jax.distributed.initialize; coordinator, process "
    "count and id from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID or "
    "Slurm / Open MPI)",
    False,
    resume=flags.MAY_CHANGE,
  )
  # Evaluation and bookkeeping.
  eval_envs: int = _flag(
    "held-out episodes per executor", 500, range=flags.AT_LEAST_ONE, resume=flags.MAY_CHANGE
  )
  eval_executors: str = _flag(
    "executors evaluated on the final policy, comma separated (cfjax.executors), from "
    + ", ".join(executors_lib.names()),
    ",".join(executors_lib.names(default=True)),
    resume=flags.MAY_CHANGE,
  )
  ema_alpha: float = _flag(
    "α of the ema / blend_ema executors (weight on the new action)",
    0.3,
    range=flags.Range(0, 1, low_open=True),
    resume=flags.MAY_CHANGE,
    paper="0.3 (also 0.1)",
  )
  te_m: float = _flag(
    "m of temporal ensembling's weights exp(-m i)",
    0.01,
    range=flags.NON_NEGATIVE,
    resume=flags.MAY_CHANGE,
    note="ACT's value",
  )
  rtc_max_guidance: float = _flag(
    "β, the clip of real-time chunking's guidance weight (executor rtc)",
    chunking.DEFAULT_MAX_GUIDANCE,
    range=flags.POSITIVE,
    resume=flags.MAY_CHANGE,
    note="the RTC paper's value",
    since="the rtc executor",
  )
  rtc_schedule: str = _flag(
    "decay of RTC's soft mask over the overlap (executors rtc and bid): exp or linear",
    "exp",
    resume=flags.MAY_CHANGE,
    choices=flow.PREFIX_SCHEDULES,
    since="the rtc executor",
  )
  bid_samples: int = _flag(
    "sampled chunks per decision of bidirectional decoding (executor bid)",
    chunking.DEFAULT_BID_SAMPLES,
    range=flags.AT_LEAST_ONE,
    resume=flags.MAY_CHANGE,
    note="the BID paper's N",
    since="the bid executor",
  )
  eval_jitter: float = _flag(
    "control-delay jitter of the evaluation, ±ms (cfjax.rollouts; 0 = none)",
    0.0,
    range=flags.NON_NEGATIVE,
    resume=flags.MAY_CHANGE,
  )
  eval_delay: int = _flag(
    "inference delay d of the evaluated executors in control steps (-1 = the run's --delay; "
    "0 <= d <= min(L-O, O))",
    -1,
    range=flags.Range(-1),
    resume=flags.MAY_CHANGE,
    hint="-1 = the run's --delay",
  )
  video: int = _flag(
    "render this many evaluation episodes per evaluated executor into <run>/videos (MuJoCo's "
    "renderer, headless: EGL or OSMesa, checked at start; 0 = none)",
    0,
    range=flags.NON_NEGATIVE,
    resume=flags.MAY_CHANGE,
    hint="episodes per executor",
  )
  video_format: str = _flag(
    "video file format: auto (mp4 with imageio-ffmpeg, else gif), mp4 or gif",
    "auto",
    resume=flags.MAY_CHANGE,
    choices=video_lib.FORMATS,
  )
  log_every: int = _flag(
    "BC updates per log line / jitted call", 100, range=flags.AT_LEAST_ONE, resume=flags.MAY_CHANGE
  )
  ckpt_every: int = _flag(
    "BC updates between checkpoints", 1000, range=flags.AT_LEAST_ONE, resume=flags.MAY_CHANGE
  )
  keep: int = _flag(
    "checkpoints kept per stage", 3, range=flags.AT_LEAST_ONE, resume=flags.MAY_CHANGE
  )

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


def _validate(c: TrainConfig) -> None:
  flags.check_ranges(c)  # every flag in its field's range or choices
  try:
    _ = c.spec
  except ValueError as e:
    raise ValueError(f"bad chunk geometry (--chunk-len/--overlap/--delay): {e}") from None
  try:
    sizes = c.hidden_sizes
  except ValueError:
    sizes = ()
  if not sizes or min(sizes) < 1:
    raise ValueError(f"--hidden must be comma-separated positive ints, got {c.hidden!r}")
  if c.eval_delay >= 0:
    try:
      chunking.ChunkSpec(c.chunk_len, c.overlap, c.eval_delay)
    except ValueError as e:
      raise ValueError(f"--eval-delay={c.eval_delay}: {e}") from None
  if c.devices > 1:
    for name in MESH_BATCHES:
      if getattr(c, name) % c.devices:
        raise ValueError(
          f"--{name.replace('_', '-')}={getattr(c, name)} does not divide by --devices="
          f"{c.devices}; every batch split over the mesh must be a multiple of it"
        )
  names = c.eval_executor_names
  unknown = [n for n in names if n not in executors_lib.REGISTRY]
  if not names or unknown or "chunkflow" not in names:
    raise ValueError(
      f"--eval-executors must list names from {executors_lib.names()} including "
      f"chunkflow, got {c.eval_executors!r}"
    )
  misfits = [n for n in names if c.policy_head not in executors_lib.REGISTRY[n].heads]
  if misfits:
    raise ValueError(
      f"--eval-executors: {misfits} need another head than --policy-head={c.policy_head} "
      f"({', '.join(f'{n}: {executors_lib.REGISTRY[n].heads}' for n in misfits)})"
    )
  built = executors_lib.build(c, names)  # a contrasting one is evaluated against bc_final
  contrasting = [n for n, ex in built.items() if ex.contrasts]
  if contrasting and c.awac_iters == 0:
    raise ValueError(
      f"--eval-executors: {contrasting} contrast the final policy against its BC checkpoint; "
      "with --awac-iters=0 the final policy is that checkpoint: run AWAC or leave them out"
    )
  if c.rtc_train_delay and c.policy_head != "flow":
    raise ValueError(
      f"--rtc-train-delay={c.rtc_train_delay} gives a flow head's draws a clean prefix: it "
      f"needs --policy-head=flow, got {c.policy_head}"
    )
  if c.rtc_train_delay >= c.chunk_len:
    raise ValueError(
      f"--rtc-train-delay={c.rtc_train_delay} must be < --chunk-len={c.chunk_len} (the prefix "
      "leaves at least one step to learn)"
    )
  if c.policy_head == "flow" and c.flow_output != "clean" and c.awac_iters > 0:
    raise ValueError(
      f"--policy-head=flow --flow-output={c.flow_output} with --awac-iters={c.awac_iters}: "
      "AWAC's likelihood needs the clean-chunk output's log-std; pass --flow-output=clean "
      "or --awac-iters=0"
    )
  if c.env_options:
    run_env.options(c)  # the syntax here; names and values against the env's config: check_env
  # The component configs validate the rest (λs, rates, τs, log-std) with their own messages.
  bc_config(c)
  awac_config(c)
  network_config(c)


# ----------------------------------------------------------------------------------------------
# The run's plan: each stage's part, resolved once.


def plan(c: TrainConfig, backend: str | None = None) -> plan_lib.RunPlan:
  """The :class:`cfjax.plan.RunPlan` of ``c``: the component configs, the executors, the
  rollout loop (``backend`` as in :func:`rollout_loop`) and every key (:mod:`cfjax.plan`'s
  streams)."""
  loop = rollout_loop(c, backend)
  final = plan_lib.EvalPlan(
    executors=executors_lib.build(c),
    num_envs=c.eval_envs,
    seed=plan_lib.eval_seed(c.seed),
    jitter=c.eval_jitter or None,  # --eval-jitter (ms); 0: none
    loop=loop,
  )
  return plan_lib.RunPlan(
    demos=plan_lib.DemoPlan(
      env=c.env,
      env_options=run_env.options(c),
      file=c.demos,
      num_episodes=c.num_demos,
      batch_size=c.demo_batch,
      action_noise=c.demo_action_noise,
      loop="host" if loop == "host" else "scan",
      key=plan_lib.stream_key(c.seed, "demos"),
    ),
    bc=plan_lib.BCPlan(
      config=bc_config(c),
      spec=c.spec,
      steps=c.bc_steps,
      ckpt_every=c.ckpt_every,
      init_key=plan_lib.stream_key(c.seed, "bc_init"),
      key=plan_lib.stream_key(c.seed, "bc"),
      fit_key=plan_lib.stream_key(c.seed, "bc_fit"),
    ),
    awac=plan_lib.AWACPlan(
      config=awac_config(c),
      spec=c.spec,
      iterations=c.awac_iters,
      num_envs=c.num_envs,
      replay_episodes=c.replay_episodes,
      executor=executors_lib.build(c, ["chunkflow"], delay=c.delay)["chunkflow"],
      noise_scale=c.awac_noise_scale,
      loop=loop,
      key=plan_lib.stream_key(c.seed, "awac"),
    ),
    eval=final,
    # chunkflow is always evaluated (_validate): the BC evaluation is its row, on the same resets.
    bc_eval=final.replace(executors={"chunkflow": final.executors["chunkflow"]}),
    loop=loop,
  )


# ----------------------------------------------------------------------------------------------
# Building a config the way the CLI does, and the env of a run.

# Flags that may change on --resume (what is evaluated and how it is logged or run, not what is
# trained; their fields say ``resume=flags.MAY_CHANGE``): the new values are stored in
# config.json and the change in provenance.json.
RESUME_MAY_CHANGE = flags.names_with(TrainConfig, flags.MAY_CHANGE)
# Flags that locate or start the run rather than configure it.
RUN_LOCATION = flags.names_with(TrainConfig, flags.LOCATION)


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
