"""Evaluate a finished run's checkpoint with other executors (no retraining).

Restores ``bc_final`` or ``awac_final`` of a ``python -m cfjax.train`` run folder (its
``config.json`` and ``demos.hdf5`` rebuild the network and its normalisers) and evaluates the
named executors on the run's held-out resets, side by side:

  python -m experiments.eval_checkpoint --run runs/arm_insert-cpu-s0 --stage bc_final \\
      --executors chunkflow "blend_raw:blend against=raw" "latest:latest" "blend_O4:blend O=4"

Executors (default: the run's ``--eval-executors``): a name of ``cfjax.executors`` (``chunkflow``,
``temporal_ensemble``, ...), built from the run's config exactly as the run built it, or
``name:kind key=value ...`` with ``kind`` a ``cfjax.chunking`` executor kind and optional
``O=``, ``L=``, ``d=`` (chunk geometry; default the run's), ``against=`` (blend source;
default the run's ``--blend-against``) and any option of the kind by its name
(``cfjax.chunking.make_executor``: ``alpha=``, ``m=``, ``max_guidance=``, ``num_samples=``,
``guidance_schedule=``, ...; the kind's default otherwise, not the run's flag), e.g.
``"rtc_b50:rtc max_guidance=50"``. Prints a Markdown table and writes ``OUT.md`` and
``OUT.json`` (``--out``). ``--video N`` also renders the first N evaluated episodes per
executor into ``OUT-videos/``. ``--sample`` executes the policy's samples (the Gaussian head's
``mean + std · ε``, the flow head's integral from ``ε``; ε standard normal, fresh at every
decision) instead of its deterministic chunk (the mean; for the flow head its
``--flow-deterministic`` one, the checkpoint's unless given). ``--arl`` also times each
executor's policy call at batch 1 (its ARL column).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import cfjax  # noqa: F401  (XLA flags before jax)

from cfjax import chunking, finished_runs, networks, pipeline, run_folder, train, video
from cfjax import config as config_lib
from cfjax import executors as executors_lib
from experiments import common


# the executor options a text spec may set: every kind option but the filter object
TEXT_OPTIONS = tuple(key for key in chunking.OPTION_CHECKS if key != "post_filter")


def _option_value(text: str):
  """An option's text as the number it spells (int, else float), else as the text itself;
  :func:`cfjax.chunking.make_executor` checks it against the kind's allowed values."""
  for kind in (int, float):
    try:
      return kind(text)
    except ValueError:
      pass
  return text


def parse_executor(text: str, base: chunking.ChunkSpec, config) -> tuple[str, chunking.Executor]:
  """``"name"`` (a ``cfjax.executors`` name) or ``"name:kind key=value ..."`` -> (name,
  Executor), on the run's ``config`` (``base``: its geometry at the evaluated delay)."""
  if ":" not in text:
    if text in executors_lib.REGISTRY:
      return text, executors_lib.build(config, [text])[text]
    raise ValueError(
      f"executor {text!r} is neither a registered name ({', '.join(executors_lib.names())}) "
      "nor 'name:kind key=value ...'"
    )
  name, rest = text.split(":", 1)
  words = rest.split()
  if not name or not words:
    raise ValueError(f"executor needs a name and a kind, got {text!r}")
  malformed = [w for w in words[1:] if "=" not in w]
  if malformed:
    raise ValueError(f"executor options are key=value, got {malformed} in {text!r}")
  kind, options = words[0], dict(w.split("=", 1) for w in words[1:])
  try:
    geometry = {k: int(options.pop(k, getattr(base, k))) for k in ("L", "O", "d")}
  except ValueError:
    raise ValueError(f"executor geometry L=, O= and d= must be ints, got {text!r}") from None
  if "against" in options:
    options["blend_against"] = options.pop("against")
  elif kind in chunking.KINDS and "blend_against" in chunking.KINDS[kind].defaults:
    options["blend_against"] = config.blend_against  # the run's blend source
  unknown = sorted(set(options) - set(TEXT_OPTIONS))
  if unknown:
    raise ValueError(
      f"unknown executor options {unknown} in {text!r}; allowed: L, O, d, against, "
      f"{', '.join(TEXT_OPTIONS)}"
    )
  kwargs = {key: _option_value(value) for key, value in options.items()}
  return name, chunking.make_executor(kind, chunking.ChunkSpec(**geometry), **kwargs)


def _error(text: str) -> int:
  """The training CLI's contract: one ``error:`` line, exit code 2."""
  print(f"error: {text}", file=sys.stderr)
  return 2


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.eval_checkpoint", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--run", required=True, help="run folder of python -m cfjax.train")
  parser.add_argument("--stage", default="bc_final", choices=("bc_final", "awac_final"))
  parser.add_argument(
    "--executors", nargs="+", default=None, help="default: the run's --eval-executors"
  )
  parser.add_argument("--eval-envs", type=int, default=0, help="default: the run's")
  parser.add_argument(
    "--jitter", type=float, default=0.0, help="control-delay jitter, ±ms (cfjax.rollouts)"
  )
  parser.add_argument(
    "--delay",
    type=int,
    default=-1,
    help="inference delay d of every executor that names no d= (default: the run's)",
  )
  parser.add_argument("--out", default="eval_checkpoint", help="writes OUT.md and OUT.json")
  parser.add_argument(
    "--video",
    type=int,
    default=0,
    help="also render this many episodes per executor into OUT-videos/ (cfjax.video)",
  )
  parser.add_argument("--video-format", default="auto", choices=video.FORMATS)
  parser.add_argument(
    "--arl",
    action="store_true",
    help="also time each executor's policy call at batch 1: the table's ARL column, ms per "
    "executed action (cfjax.timing.arl; for rtc and bid the whole guided or N-sample draw)",
  )
  parser.add_argument(
    "--sample",
    action="store_true",
    help="execute samples of the policy (noise ε ~ N(0, I) at every decision) instead of its "
    "deterministic chunk",
  )
  parser.add_argument(
    "--flow-deterministic",
    default=None,
    choices=networks.FLOW_DETERMINISTIC,
    help="a flow run's deterministic chunk (mean or ode, as cfjax.train's flag; default: the "
    "checkpoint's, ode for flow runs from before the flag)",
  )
  args = parser.parse_args(argv)
  if args.video < 0:
    parser.error(f"--video must be >= 0, got {args.video}")
  if args.eval_envs < 0:
    parser.error(f"--eval-envs must be >= 1 (or 0: the run's), got {args.eval_envs}")
  if not run_folder.RunFolder(args.run).has_run:
    return _error(f"--run {args.run}: no run there (no config.json of python -m cfjax.train)")
  try:
    backend = video.gl_backend() if args.video else None  # before any work
    config, env, _, policy, _, params = finished_runs.restore_finished(args.run, args.stage)
    if args.flow_deterministic is not None:
      policy = finished_runs.with_flow_deterministic(policy, args.flow_deterministic)
  except train.USER_ERRORS as e:
    return _error(str(e))
  try:
    if args.delay >= 0:
      config = dataclasses.replace(config, eval_delay=args.delay)
    base = chunking.ChunkSpec(
      config.chunk_len, config.overlap, executors_lib.evaluated_delay(config)
    )
    texts = args.executors or list(config.eval_executor_names)
    executors = dict(parse_executor(text, base, config) for text in texts)
  except ValueError as e:
    parser.error(str(e))
  try:
    weak = finished_runs.contrast_params(args.run, args.stage, executors)
  except train.USER_ERRORS as e:
    return _error(str(e))
  plan = config_lib.plan(config).eval
  result = pipeline.evaluate_run(
    plan.replace(executors=executors, num_envs=args.eval_envs or config.eval_envs),
    env,
    policy,
    params,
    weak_params=weak,
    jitter=args.jitter or None,
    deterministic=not args.sample,
    return_trajectories=bool(args.video),
    record_qpos=bool(args.video),  # the videos are of these episodes
    measure_arl=args.arl,
  )
  command = common.command_line("experiments.eval_checkpoint", argv)
  text = "\n".join(
    [result.markdown, "", f"Command: `{command}`", "", f"Machine: {common.machine_line()}", ""]
  )
  if args.video:
    paths = video.write_env_videos(
      env,
      result.trajectories,
      f"{args.out}-videos",
      num=args.video,
      fmt=args.video_format,
      backend=backend,
    )
    text += "\nVideos: " + ", ".join(str(p) for p in paths) + "\n"
  print(text)
  common.write_outputs(
    args.out,
    {
      "run": args.run,
      "stage": args.stage,
      "table": result.table,
      "config": result.config,
      "command": command,
    },
    text,
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
