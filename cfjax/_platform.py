"""Process-level set-up that must happen before JAX or MJX is imported.

* XLA's CPU fusion emitters make MJX collapse on kinematic chains deeper than ~4 joints
  (measured on a 2-core CPU: a 6-joint chain ran 1.4k physics steps/s with them and 169k
  without, batch 256). :func:`configure_xla_flags` appends
  ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` unless the user already names
  that flag.
* XLA:CPU's multi-threaded Eigen pool deadlocked batched MJX rollouts of ``arm_insert`` at
  batch 256 under jaxlib 0.10.2 (every thread asleep in ``block_until_ready``; the known
  XLA:CPU issue); with ``--xla_cpu_multi_thread_eigen=false`` the same demo generation ran to
  completion. cfjax appends that flag too (again unless named). Both flags only touch XLA's CPU
  backend.
* ``mujoco.mjx`` prints "Failed to import warp" on import when NVIDIA warp is absent.
  :func:`import_mjx` imports it with that chatter swallowed so cfjax's output stays clean.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
CPU_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
# (flag name, flag) appended to XLA_FLAGS unless the user's XLA_FLAGS already name the flag.
CPU_FLAGS = (("xla_cpu_use_fusion_emitters", CPU_FUSION_FLAG),
             ("xla_cpu_multi_thread_eigen", CPU_EIGEN_FLAG))


def configure_xla_flags(environ: dict | None = None) -> str:
  """Appends cfjax's CPU flags to ``XLA_FLAGS``, each unless the user already names it.

  Args:
    environ: the environment mapping to edit (``os.environ`` by default).

  Returns:
    The resulting ``XLA_FLAGS`` value.
  """
  environ = os.environ if environ is None else environ
  flags = environ.get("XLA_FLAGS", "")
  for name, flag in CPU_FLAGS:
    if name not in flags:
      flags = f"{flags} {flag}".strip()
  environ["XLA_FLAGS"] = flags
  return flags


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


configure_xla_flags()
