"""``python -m cfjax.train --env=arm_insert``: the ChunkFlow pipeline end to end.

demonstrations (the env's scripted expert, or a file) -> BC with ``L_sup = L_BC + L_cont +
L_bdry`` on consecutive chunk-window pairs, history corruption and scheduled sampling toward an
EMA actor -> AWAC fine-tuning on batched rollouts of the current policy with the blending
executor plus the demonstrations -> evaluation on held-out seeds with ChunkFlow's executor and
the baselines on the same checkpoint -> ``report.md`` and plots.

Run folder (``--out``): its files are named in :mod:`cfjax.run_folder` (config.json,
demos.hdf5, checkpoints/, metrics.jsonl, results.json, report.md, figures, videos/, ...).

Every flag is a field of :class:`cfjax.config.TrainConfig` (the one home of the settings, their
defaults and presets); this module is the command line over it and :func:`cfjax.pipeline.run`.
Seeds: each stage draws its own stream of ``--seed`` (``cfjax.plan.STREAMS``); evaluation
uses ``cfjax.plan.eval_seed(seed)``, disjoint from training, the same for every executor.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any, Sequence

from cfjax import checkpoint as ckpt
from cfjax import config as config_lib
from cfjax import data as data_lib
from cfjax import errors
from cfjax import flags
from cfjax import interrupts
from cfjax import presets
from cfjax import run_folder
from cfjax import video as video_lib


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
  """Defaults shown; the epilog's layout kept as written."""


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m cfjax.train",
    description="Train a ChunkFlow policy: expert demonstrations -> BC with seam and "
    "continuity losses -> AWAC fine-tuning -> evaluation of ChunkFlow and the baselines.",
    formatter_class=_HelpFormatter,
    epilog="The run folder (--out):\n" + run_folder.layout_text(),
  )
  base = config_lib.TrainConfig()
  for field in dataclasses.fields(config_lib.TrainConfig):
    default = getattr(base, field.name)
    preset_values = {
      p: presets.PRESETS[p][field.name]
      for p in presets.PRESETS_ORDER
      if field.name in presets.PRESETS[p]
    }
    text = field.metadata["help"]
    if preset_values:
      text += " [presets: " + ", ".join(f"{p}={v}" for p, v in preset_values.items()) + "]"
    kwargs: dict[str, Any] = dict(help=text, default=default, dest=field.name)
    if field.type in ("bool", bool):
      kwargs.update(type=flags.parse_bool, nargs="?", const=True)
    elif field.name == "preset":
      kwargs.update(choices=presets.PRESETS_ORDER)
    else:
      kwargs.update(type={"int": int, "float": float, "str": str}.get(field.type, str))
    parser.add_argument(flags.flag_name(field.name), **kwargs)
  return parser


def parse_args(argv: Sequence[str] | None = None) -> tuple[config_lib.TrainConfig, frozenset[str]]:
  """``(config, given)``: defaults <- preset <- the flags given on the command line, and the
  names of the fields given there (``--resume`` checks them against the stored run)."""
  parser = build_parser()
  args = parser.parse_args(argv)
  names = {f.name: flags.flag_name(f.name) for f in dataclasses.fields(config_lib.TrainConfig)}
  given = frozenset(
    name
    for name, flag in names.items()
    if any(
      a == flag or a.startswith(flag + "=") for a in (argv if argv is not None else sys.argv[1:])
    )
  )
  values = presets.preset_values(args.preset, args.env)
  values.update({k: v for k, v in vars(args).items() if k in given or k not in values})
  try:
    return config_lib.TrainConfig(**values), given
  except ValueError as e:
    parser.error(str(e))
    raise  # unreachable


def config_from_args(argv: Sequence[str] | None = None) -> config_lib.TrainConfig:
  """Defaults <- preset <- the flags given on the command line."""
  return parse_args(argv)[0]


# What ``main`` reports as one ``error:`` line (exit 2) instead of a traceback.
USER_ERRORS = (
  errors.NonFiniteLossError,
  errors.RunFolderError,
  errors.RunConfigError,
  errors.RunLockedError,
  errors.WriteError,
  ckpt.CheckpointMismatchError,
  ckpt.CheckpointCorruptError,
  data_lib.DemoFormatError,
  video_lib.VideoBackendError,
)


def main(argv: Sequence[str] | None = None) -> int:
  config, given = parse_args(argv)
  try:
    result = train(config, given=given)
  except USER_ERRORS as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except interrupts.RunInterrupted as e:
    print(f"stopped: {e}", file=sys.stderr)
    return interrupts.EXIT_CODE
  print(f"report: {result['report']}")
  return 0


def train(config: config_lib.TrainConfig, given: frozenset[str] | None = None) -> dict:
  """Runs the whole pipeline; returns ``{"run_dir", "report", "results", ...}``.

  ``given``: the fields set explicitly (the CLI's flags); with ``--resume`` each must equal the
  stored run's value unless it is one of :data:`cfjax.config.RESUME_MAY_CHANGE` (then the new
  value is used and stored). None (the Python API's default): the stored config is used as it is.
  """
  # Imported here so `--help` and config errors answer without building MJX models.
  from cfjax import pipeline  # pylint: disable=import-outside-toplevel

  return pipeline.run(config, given=given)


if __name__ == "__main__":
  sys.exit(main())
