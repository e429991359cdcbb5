"""What made a run: the code's git commit, the machine and the installed versions.

``describe()`` returns a JSON-friendly record that ``cfjax.pipeline`` writes into every run
folder (``provenance.json``; one entry per start or resume) and ``report.md`` prints, so a
figure can be traced to the code, packages and device that produced it.
"""

from __future__ import annotations

import importlib.metadata
import os
import pathlib
import platform
import subprocess
import sys

# The packages whose versions a published number depends on (distribution names).
PACKAGES = (
  "jax",
  "jaxlib",
  "mujoco",
  "mujoco-mjx",
  "brax",
  "flax",
  "optax",
  "orbax-checkpoint",
  "chex",
  "numpy",
  "scipy",
  "h5py",
)


def package_versions(names=PACKAGES) -> dict[str, str | None]:
  """``{distribution: version}`` of the installed packages (None where not installed)."""
  out = {}
  for name in names:
    try:
      out[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      out[name] = None
  return out


def git_state(path: os.PathLike | str | None = None) -> dict[str, object]:
  """``{"commit": sha or None, "dirty": bool or None}`` of the checkout holding ``path``
  (default: this package's source). None where it is not a git checkout (an installed wheel)
  or git is missing."""
  where = pathlib.Path(path or pathlib.Path(__file__).resolve().parent)
  try:
    commit = subprocess.run(
      ["git", "rev-parse", "HEAD"],
      cwd=where,
      capture_output=True,
      text=True,
      timeout=10,
      check=True,
    ).stdout.strip()
    status = subprocess.run(
      ["git", "status", "--porcelain", "--untracked-files=no"],
      cwd=where,
      capture_output=True,
      text=True,
      timeout=10,
      check=True,
    ).stdout
  except (OSError, subprocess.SubprocessError):
    return {"commit": None, "dirty": None}
  return {"commit": commit or None, "dirty": bool(status.strip())}


def device_description() -> str:
  """``"<device kind> (<platform>, <n> device(s)), <cores> CPU cores, <arch>"``."""
  import jax  # pylint: disable=import-outside-toplevel

  dev = jax.devices()[0]
  return (
    f"{getattr(dev, 'device_kind', dev.platform)} ({dev.platform}, "
    f"{jax.device_count()} device(s)), {os.cpu_count()} CPU cores, {platform.machine()}"
  )


def describe() -> dict[str, object]:
  """The whole record: git state, device, Python, platform and package versions."""
  return {
    "git": git_state(),
    "device": device_description(),
    "python": platform.python_version(),
    "platform": platform.platform(),
    "argv": list(sys.argv),
    "cwd": os.getcwd(),
    "versions": package_versions(),
  }


def markdown(record: dict) -> str:
  """A few Markdown lines of ``record`` (for report.md)."""
  git = record.get("git") or {}
  commit = git.get("commit") or "unknown (not a git checkout)"
  if git.get("dirty"):
    commit += " (with uncommitted changes)"
  versions = ", ".join(
    f"{k} {v}" for k, v in (record.get("versions") or {}).items() if v is not None
  )
  return "\n".join(
    [
      f"Code: cfjax at git commit {commit}.",
      f"Device: {record.get('device')}; Python {record.get('python')}.",
      f"Versions: {versions}.",
    ]
  )
