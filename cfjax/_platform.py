"""Process-level set-up that must happen before JAX or MJX is imported.

* XLA's CPU fusion emitters make MJX collapse on kinematic chains deeper than ~4 joints
  (measured on a 2-core CPU: a 6-joint chain ran 1.4k physics steps/s with them and 169k
  without, batch 256). :func:`configure_xla_flags` appends
  ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` unless the user already names
  that flag, for jaxlib < 0.11 only: XLA in jaxlib 0.11 no longer knows the flag and aborts
  the process on it ("Unknown flag in XLA_FLAGS", seen with jax 0.11.2 on an H200).
* Batched MJX deadlocked on XLA:CPU under jaxlib 0.10.x (arm_insert demo generation at batch
  256, arm_reach stepping and rollouts at batch 4096, on a 2-core machine): every thread
  asleep, the main one in ``block_until_ready``. gdb showed both intra-op pool workers inside
  jaxlib's batched LAPACK Cholesky (``lapack_spotrf_ffi`` -> ``ParallelBatchMap`` ->
  ``BlockingCounter::Wait``, called from MJX's mass-matrix factorisation and Newton solver),
  each waiting for batch sub-tasks queued to the same, now exhausted, pool. jaxlib 0.10.2
  schedules those sub-tasks on the pool and blocks; 0.11 compiles that parallel path out of
  open-source builds. :func:`use_hlo_cholesky_on_cpu` therefore lowers ``lax.linalg.cholesky``
  on CPU to XLA's own Cholesky op (expanded into plain loops, no LAPACK call) for jaxlib < 0.11;
  ``import cfjax`` does this; GPU lowerings are untouched. With it, the same demo generation
  (512 episodes, batch 256) and batch-4096 stepping ran to completion every time. Turning off
  XLA's multi-threaded Eigen did not help (batch-4096 stepping still hung), so cfjax leaves it.
* ``mujoco.mjx`` prints "Failed to import warp" on import when NVIDIA warp is absent.
  :func:`import_mjx` imports it with that chatter swallowed so cfjax's output stays clean.
* ``import mujoco`` raises (a 36-line traceback) when ``MUJOCO_GL`` names no backend, though
  cfjax renders only in child processes and only for ``--video``. :func:`set_aside_bad_mujoco_gl`
  moves such a value to ``CFJAX_REQUESTED_MUJOCO_GL`` (``MUJOCO_GL=disable`` for this process
  and its children), so every run without video works, and ``cfjax.video.gl_backend`` reports
  the value in one line where rendering is asked for.
"""

from __future__ import annotations

import contextlib
from importlib import metadata
import io
import os
import sys

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
# (flag name, flag) appended to XLA_FLAGS unless the user's XLA_FLAGS already name the flag.
CPU_FLAGS = (("xla_cpu_use_fusion_emitters", CPU_FUSION_FLAG),)


# The CPU flags exist in XLA up to jaxlib 0.10; later versions abort on them.
CPU_FLAGS_BEFORE = (0, 11)


def installed_jaxlib_version() -> tuple[int, ...]:
  """``(major, minor)`` of the installed jaxlib, read without importing it; () if unknown."""
  try:
    text = metadata.version("jaxlib")
  except metadata.PackageNotFoundError:
    return ()
  return tuple(int(p) for p in text.split(".")[:2] if p.isdigit())


def configure_xla_flags(
  environ: dict | None = None, jaxlib_version: tuple[int, ...] | None = None
) -> str:
  """Appends cfjax's CPU flags to ``XLA_FLAGS``, each unless the user already names it.

  Args:
    environ: the environment mapping to edit (``os.environ`` by default).
    jaxlib_version: ``(major, minor)``; default the installed one. From
      :data:`CPU_FLAGS_BEFORE` on, nothing is added (that XLA rejects the flags).

  Returns:
    The resulting ``XLA_FLAGS`` value.
  """
  environ = os.environ if environ is None else environ
  flags = environ.get("XLA_FLAGS", "")
  version = installed_jaxlib_version() if jaxlib_version is None else tuple(jaxlib_version)
  if version and version >= CPU_FLAGS_BEFORE:
    return flags
  for name, flag in CPU_FLAGS:
    if name not in flags:
      flags = f"{flags} {flag}".strip()
  environ["XLA_FLAGS"] = flags
  return flags


def use_hlo_cholesky_on_cpu() -> bool:
  """Lowers ``lax.linalg.cholesky`` on CPU to XLA's Cholesky op for jaxlib < 0.11.

  Works around the jaxlib 0.10 batched-LAPACK deadlock (module docstring). Call before the
  first compile that uses a Cholesky factorisation; a no-op returning False on jaxlib >= 0.11.

  Returns:
    True when the CPU lowering was replaced.
  """
  import jaxlib  # pylint: disable=import-outside-toplevel

  version = tuple(int(p) for p in jaxlib.__version__.split(".")[:2] if p.isdigit())
  if version >= (0, 11):
    return False
  # pylint: disable=import-outside-toplevel,protected-access
  from jax._src.interpreters import mlir
  from jax._src.lax import linalg

  mlir.register_lowering(linalg.cholesky_p, linalg._cholesky_lowering, platform="cpu")
  return True


def jax_already_initialised() -> bool:
  """True when a JAX backend was created before cfjax could set XLA_FLAGS."""
  xb = sys.modules.get("jax._src.xla_bridge")
  return bool(xb is not None and getattr(xb, "_backends", None))


def import_mjx():
  """Imports and returns ``mujoco.mjx`` without its warp import chatter."""
  if "mujoco.mjx" in sys.modules:
    return sys.modules["mujoco.mjx"]
  with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # pylint: disable=import-outside-toplevel
  return mjx


# mujoco's own list (mujoco/rendering/classic/gl_context.py) for Linux, Windows and macOS.
VALID_MUJOCO_GL = (
  *("disable", "disabled", "off", "false", "0", "enable", "enabled", "on", "true", "1", ""),
  *("glfw", "glx", "egl", "osmesa", "wgl", "cgl"),
)
REQUESTED_MUJOCO_GL = "CFJAX_REQUESTED_MUJOCO_GL"


def set_aside_bad_mujoco_gl(environ: dict | None = None) -> str | None:
  """If ``MUJOCO_GL`` names no backend mujoco knows, moves it to ``CFJAX_REQUESTED_MUJOCO_GL``
  and sets ``MUJOCO_GL=disable`` (before ``mujoco`` is imported); returns the bad value, or
  None when there was nothing to do."""
  environ = os.environ if environ is None else environ
  value = environ.get("MUJOCO_GL")
  if value is None or value.strip().lower() in VALID_MUJOCO_GL or "mujoco" in sys.modules:
    return None
  environ[REQUESTED_MUJOCO_GL] = value
  environ["MUJOCO_GL"] = "disable"
  return value


configure_xla_flags()
set_aside_bad_mujoco_gl()
