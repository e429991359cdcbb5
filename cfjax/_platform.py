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
* jaxlib 0.11's XLA:CPU deadlocked on a process limited to 2 cores (a 16-core host, the
  process pinned with ``taskset`` to 2 of them, jax 0.11.2): the evaluation after BC hung with
  every thread asleep (both Eigen pool threads on a futex, the main thread in
  ``device_get``), in every run tried (8 of 8 sweep runs, and 4 of 4 reproductions with 500
  or 64 episodes, host or flat rollout loop). The same run completed on 3, 4 and 5 cores, and
  on 2 cores with XLA's multi-threaded Eigen turned off. :func:`configure_xla_flags` therefore
  appends ``--xla_cpu_multi_thread_eigen=false`` for jaxlib >= 0.11 when the process may run
  on at most :data:`FEW_CORES` cores. jaxlib 0.10 on a 2-core machine does not hang (this
  project's CI), so nothing changes there.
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
SERIAL_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"

# The fusion flag exists in XLA up to jaxlib 0.10; later versions abort on it.
CPU_FLAGS_BEFORE = (0, 11)
# At most this many usable cores, jaxlib >= 0.11's multi-threaded Eigen deadlocks (docstring).
FEW_CORES = 2


def usable_cores() -> int:
  """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` off Linux)."""
  try:
    return max(1, len(os.sched_getaffinity(0)))
  except AttributeError:  # pragma: no cover  (not Linux)
    return max(1, os.cpu_count() or 1)


def cpu_flags(jaxlib_version: tuple[int, ...], cores: int) -> tuple[tuple[str, str], ...]:
  """``((flag name, flag), ...)`` cfjax adds to ``XLA_FLAGS`` for this jaxlib ``(major,
  minor)`` (``()``: unknown, read as older than 0.11) and this many usable cores."""
  new_xla = bool(jaxlib_version) and tuple(jaxlib_version) >= CPU_FLAGS_BEFORE
  if not new_xla:
    return (("xla_cpu_use_fusion_emitters", CPU_FUSION_FLAG),)
  if cores <= FEW_CORES:
    return (("xla_cpu_multi_thread_eigen", SERIAL_EIGEN_FLAG),)
  return ()


def installed_jaxlib_version() -> tuple[int, ...]:
  """``(major, minor)`` of the installed jaxlib, read without importing it; () if unknown."""
  try:
    text = metadata.version("jaxlib")
  except metadata.PackageNotFoundError:
    return ()
  return tuple(int(p) for p in text.split(".")[:2] if p.isdigit())


def configure_xla_flags(
  environ: dict | None = None,
  jaxlib_version: tuple[int, ...] | None = None,
  cores: int | None = None,
) -> str:
  """Appends cfjax's CPU flags (:func:`cpu_flags`) to ``XLA_FLAGS``, each unless the user
  already names it.

  Args:
    environ: the environment mapping to edit (``os.environ`` by default).
    jaxlib_version: ``(major, minor)``; default the installed one.
    cores: the usable cores; default :func:`usable_cores`.

  Returns:
    The resulting ``XLA_FLAGS`` value.
  """
  environ = os.environ if environ is None else environ
  flags = environ.get("XLA_FLAGS", "")
  version = installed_jaxlib_version() if jaxlib_version is None else tuple(jaxlib_version)
  wanted = cpu_flags(version, usable_cores() if cores is None else int(cores))
  if not wanted:
    return flags
  for name, flag in wanted:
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
