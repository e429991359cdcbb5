"""Process set-up: cfjax's CPU XLA flags and a silent import."""

import os
import subprocess
import sys

from cfjax import _platform


def test_flags_appended_to_user_flags():
  env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
  flags = _platform.configure_xla_flags(env, (0, 10), cores=2)
  assert flags == "--xla_dump_to=/tmp/x --xla_cpu_use_fusion_emitters=false"
  assert env["XLA_FLAGS"] == flags
  # Idempotent.
  assert _platform.configure_xla_flags(env, (0, 10), cores=2) == flags


def test_flags_the_user_names_are_left_alone():
  env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
  assert _platform.configure_xla_flags(env, (0, 10), cores=2) == env["XLA_FLAGS"]
  assert "=false" not in env["XLA_FLAGS"]
  assert _platform.configure_xla_flags({}, (0, 10), cores=16) == (
    "--xla_cpu_use_fusion_emitters=false"
  )
  # jaxlib 0.11's XLA aborts on the fusion flag: nothing is added there on many cores.
  env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
  assert _platform.configure_xla_flags(env, (0, 11), cores=3) == "--xla_dump_to=/tmp/x"
  assert _platform.configure_xla_flags({}, (0, 12), cores=16) == ""
  env = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=true"}
  assert _platform.configure_xla_flags(env, (0, 11), cores=2) == env["XLA_FLAGS"]


def test_jaxlib_0_11_on_at_most_two_cores_gets_single_threaded_eigen():
  # The 2-core deadlock under jaxlib 0.11 (module docstring): Eigen's pool off at <= 2 cores.
  for cores in (1, 2):
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    got = _platform.configure_xla_flags(env, (0, 11), cores=cores)
    assert got == "--xla_dump_to=/tmp/x --xla_cpu_multi_thread_eigen=false"
    assert env["XLA_FLAGS"] == got
    assert "fusion_emitters" not in got  # that XLA aborts on the fusion flag
  assert _platform.cpu_flags((0, 11), 3) == ()
  assert _platform.cpu_flags((0, 10), 2) == (
    ("xla_cpu_use_fusion_emitters", "--xla_cpu_use_fusion_emitters=false"),
  )
  assert _platform.cpu_flags((), 2) == _platform.cpu_flags((0, 10), 2)  # unknown: the old rule


def test_usable_cores_is_the_affinity():
  assert _platform.usable_cores() == len(os.sched_getaffinity(0))


def test_cpu_cholesky_is_lapack_free_and_correct():
  # jaxlib 0.10's batched LAPACK potrf can deadlock the CPU pool; cfjax lowers it to XLA's op.
  import jax
  import jax.numpy as jnp
  import jaxlib
  import numpy as np

  a = jax.random.normal(jax.random.PRNGKey(0), (64, 5, 5))
  spd = a @ jnp.swapaxes(a, -1, -2) + 5 * jnp.eye(5)
  fn = jax.jit(jax.vmap(jnp.linalg.cholesky))
  hlo = fn.lower(spd).as_text()
  if tuple(int(p) for p in jaxlib.__version__.split(".")[:2]) < (0, 11):
    assert "potrf" not in hlo
  np.testing.assert_allclose(fn(spd), np.linalg.cholesky(np.asarray(spd)), rtol=1e-4, atol=1e-5)


def test_import_is_silent_and_sets_flags_before_jax():
  code = (
    "import os, cfjax, envs, jax; "
    "assert 'xla_cpu_use_fusion_emitters=false' in os.environ['XLA_FLAGS']; "
    "import mujoco.mjx"
  )
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  out = subprocess.run(
    [sys.executable, "-c", code],
    capture_output=True,
    text=True,
    env=env,
    cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    check=True,
  )
  assert out.stdout == ""
  assert "warp" not in out.stderr.lower()
