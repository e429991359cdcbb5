"""What every experiment shares: argument syntax, configs from flags, statistics, output.

* ``parse_variant("name:flag=value ...")`` is the one syntax of a named configuration
  (``cfjax.train`` flags, with or without ``--``); :func:`train_config` turns flags into a
  :class:`cfjax.config.TrainConfig` (from the defaults and preset, or on top of a run's
  stored config), typed and validated by the training CLI's own parser.
* :func:`parse_seeds`, :func:`parse_ints`: comma-separated lists.
* :func:`paired_difference`: the paired difference of two per-seed (or per-run) series with its
  95% CI and which side is better.
* :func:`share_compilation_cache`: one persistent JAX compilation cache for a process and the
  runs it starts.
* :func:`machine_info` / :func:`machine_line`: the device and versions (``cfjax.provenance``);
  :func:`write_outputs` writes ``OUT.md`` and ``OUT.json`` atomically, naming the command;
  :func:`publish` adds a table's title and its command-and-device footer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import pathlib
import shlex
import sys
from typing import TYPE_CHECKING, Any, Mapping, Sequence

# cfjax is imported inside the functions that need it, so that a benchmark can parse its
# arguments (and set XLA flags from them) before jax is imported.
if TYPE_CHECKING:
  from cfjax.config import TrainConfig


def parse_variant(text: str, what: str = "--variant") -> tuple[str, list[str]]:
  """``"name:flag=v flag2=w"`` -> ``("name", ["--flag=v", "--flag2=w"])``; the name is
  letters, digits, ``-`` and ``_`` (it names a run folder)."""
  if ":" not in text:
    raise ValueError(f"{what} must look like 'name:flag=value ...', got {text!r}")
  name, flags = text.split(":", 1)
  if not name or not name.replace("_", "").replace("-", "").isalnum():
    raise ValueError(
      f"{what} needs a name of letters, digits, '-' and '_' before ':', got {text!r}"
    )
  return name, as_flags(flags)


def as_flags(text: str) -> list[str]:
  """``"a=1 --b=2"`` -> ``["--a=1", "--b=2"]`` (shell-style words)."""
  return ["--" + f.lstrip("-") for f in shlex.split(text)]


def train_config(flags: Sequence[str], base: TrainConfig | None = None) -> TrainConfig:
  """The config of ``cfjax.train`` ``flags``: defaults <- preset <- flags, as the CLI builds
  it; with ``base`` (a run's stored config), only the flags given replace its fields. A bad
  flag is a ``ValueError`` with the CLI's message."""
  from cfjax import train  # pylint: disable=import-outside-toplevel  (the CLI's parser)

  captured = io.StringIO()
  try:
    with contextlib.redirect_stderr(captured):
      config, given = train.parse_args(list(flags))
  except SystemExit:  # argparse's own message (its last line), as a ValueError
    lines = captured.getvalue().strip().splitlines() or ["bad flags"]
    raise ValueError(lines[-1].split("error: ", 1)[-1]) from None
  if base is None:
    return config
  return dataclasses.replace(base, **{name: getattr(config, name) for name in given})


def run_config(run_dir: pathlib.Path | str) -> TrainConfig:
  """The stored config of a run folder, read and checked as ``--resume`` reads it."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import run_start  # pylint: disable=import-outside-toplevel

  return run_start.prepare_run_dir(config_lib.TrainConfig(out=str(run_dir), resume=True))[1]


def parse_seeds(text: str) -> list[int]:
  """``"0,1,2"`` -> ``[0, 1, 2]``; distinct ints."""
  try:
    seeds = [int(s) for s in text.split(",") if s.strip()]
  except ValueError:
    raise ValueError(f"--seeds must be comma-separated ints, got {text!r}") from None
  if not seeds or len(set(seeds)) != len(seeds):
    raise ValueError(f"--seeds must name distinct seeds, got {text!r}")
  return seeds


def template_seeds(text: str, runs: Sequence[str]) -> list[int | None]:
  """The seeds of ``--seeds`` for run arguments that are ``{seed}`` templates, or ``[None]``
  (the runs as given) without it; a ValueError if a run lacks the placeholder."""
  if not text:
    return [None]
  seeds = parse_seeds(text)
  missing = [r for r in runs if "{seed}" not in r]
  if missing:
    raise ValueError(f"with --seeds every run argument needs a {{seed}} placeholder: {missing}")
  return seeds


def parse_ints(text: str) -> tuple[int, ...]:
  """``"1,256,1024"`` -> ``(1, 256, 1024)``; positive ints."""
  try:
    values = tuple(int(v) for v in str(text).split(",") if v.strip())
  except ValueError:
    raise ValueError(f"expected comma-separated ints, got {text!r}") from None
  if not values or min(values) < 1:
    raise ValueError(f"expected comma-separated positive ints, got {text!r}")
  return values


def summary(values: Sequence[float]) -> dict[str, float]:
  """``{"mean", "std", "sem", "ci95", "n"}`` of ``values`` (NaNs dropped)."""
  from cfjax import metrics as metrics_lib  # pylint: disable=import-outside-toplevel

  return metrics_lib.summarize({"x": list(values)})["x"]


def paired_difference(a: Mapping[Any, float], b: Mapping[Any, float], sense: int) -> dict:
  """Paired difference ``a - b`` over the keys (seeds, runs) both have, its 95% CI and a
  verdict: ``first`` / ``second`` is better (``sense`` +1: higher is better, -1: lower), ``no
  clear difference`` (the CI holds 0) or ``undetermined`` (fewer than 2 pairs)."""
  keys = [k for k in a if k in b]
  diffs = [a[k] - b[k] for k in keys if not (math.isnan(a[k]) or math.isnan(b[k]))]
  stats = summary(diffs)
  mean, half = stats["mean"], stats["ci95"]
  if not diffs or math.isnan(half):
    verdict = "undetermined"
  elif mean - half > 0:
    verdict = "first" if sense > 0 else "second"
  elif mean + half < 0:
    verdict = "second" if sense > 0 else "first"
  else:
    verdict = "no clear difference"
  return {
    "diff_mean": mean,
    "diff_ci95": half,
    "diff_std": stats["std"],
    "n": stats["n"],
    "better": verdict,
    "seeds_to_resolve": seeds_to_resolve(mean, stats["std"]),
  }


def seeds_to_resolve(mean: float, std: float, max_n: int = 10_000) -> float:
  """The fewest paired seeds n whose 95% interval ``± t_{.975, n-1} · std / √n`` would exclude
  0 if the paired differences kept this ``mean`` and ``std``; ``inf`` for a zero or undefined
  mean (or beyond ``max_n``), 2 for a zero spread. An estimate from the measured variance."""
  import scipy.stats  # pylint: disable=import-outside-toplevel

  if any(math.isnan(x) for x in (mean, std)) or mean == 0:
    return math.inf
  if std == 0:
    return 2.0
  for n in range(2, max_n + 1):
    if scipy.stats.t.ppf(0.975, n - 1) * std / math.sqrt(n) < abs(mean):
      return float(n)
  return math.inf


def format_ci(stats: Mapping[str, float], precision: int = 3) -> str:
  """``"mean ± ci95"`` (the mean alone where the CI is undefined; ``n/a`` without a mean)."""
  mean, half = stats.get("mean", float("nan")), stats.get("ci95", float("nan"))
  if mean is None or math.isnan(mean):
    return "n/a"
  return f"{mean:.{precision}f}" + (
    "" if half is None or math.isnan(half) else f" ± {half:.{precision}f}"
  )


def share_compilation_cache(folder: pathlib.Path | str) -> str:
  """One persistent JAX compilation cache for this process and the processes it starts, so a
  process loads what an earlier one compiled. The cache already configured (by
  ``$JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is kept; without one, ``folder``, keeping
  every program (no minimum compile time). It is exported to the environment, which a started
  process's JAX reads when imported (this process's JAX has read it already, so it is
  configured directly). Returns the cache folder.

  It imports cfjax first: cfjax's XLA flags (:mod:`cfjax._platform`) reach XLA only if they are
  set before the first JAX computation, and an experiment that made a key before its first
  cfjax import otherwise ran with XLA's default CPU fusion, other rounding than every run
  (docs/results.md, "AWAC from one BC checkpoint")."""
  import cfjax  # noqa: F401  pylint: disable=import-outside-toplevel,unused-import
  import jax  # pylint: disable=import-outside-toplevel

  cache = jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR")
  if not cache:
    cache = str(folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_compilation_cache_dir", cache)
  os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(
    jax.config.jax_persistent_cache_min_compile_time_secs
  )
  return cache


def machine_info() -> dict:
  """The git state, device, Python, platform and package versions of this process."""
  from cfjax import provenance  # pylint: disable=import-outside-toplevel

  return provenance.describe()


def machine_line() -> str:
  """One line naming the device and host (for a table's footer)."""
  from cfjax import provenance  # pylint: disable=import-outside-toplevel

  return provenance.device_description()


def command_line(module: str, argv: Sequence[str] | None = None) -> str:
  """``python -m <module> <args>`` of this call (``argv`` default: ``sys.argv[1:]``)."""
  args = list(sys.argv[1:] if argv is None else argv)
  return " ".join(["python", "-m", module, shlex.join(args)]).strip()


def publish(
  out: pathlib.Path | str,
  module: str,
  argv: Sequence[str] | None,
  title: str,
  body: Sequence[str],
  payload: Mapping[str, Any],
) -> pathlib.Path:
  """Prints ``# title``, ``body`` and the footer (the command and the device), and writes it
  with ``payload`` as ``OUT.md`` / ``OUT.json`` (:func:`write_outputs`)."""
  text = "\n".join(
    [
      f"# {title}",
      "",
      *body,
      "",
      f"Command: `{command_line(module, argv)}`",
      "",
      f"Device: {machine_line()}.",
    ]
  )
  print(text, flush=True)
  return write_outputs(out, payload, text + "\n")


def write_outputs(out: pathlib.Path | str, payload: Mapping[str, Any], text: str) -> pathlib.Path:
  """Writes ``OUT.md`` (``text``) and ``OUT.json`` (``payload`` plus ``machine``), each
  atomically; ``out`` may end in ``.json`` or ``.md`` or neither. Returns the JSON path."""
  from cfjax import fileio  # pylint: disable=import-outside-toplevel

  stem = pathlib.Path(out)
  if stem.suffix in (".json", ".md"):
    stem = stem.with_suffix("")
  stem.parent.mkdir(parents=True, exist_ok=True)
  fileio.write_text_atomic(stem.with_suffix(".md"), text)
  record = _str_keys({**payload, "machine": payload.get("machine", machine_info())})
  return fileio.write_json_atomic(stem.with_suffix(".json"), record)


def _str_keys(obj):
  """``obj`` with int dict keys (seeds) written as strings, as ``json.dumps`` would."""
  if isinstance(obj, Mapping):
    return {str(k) if isinstance(k, int) else k: _str_keys(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [_str_keys(v) for v in obj]
  return obj
