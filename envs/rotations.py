"""Rotations and interpolation of the arm envs' experts (pure JAX, unbatched): minimum-jerk
time scaling, frames, quaternions, slerp, angle wrapping."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp


def min_jerk(s: jax.Array) -> jax.Array:
  """Minimum-jerk time scaling ``10 s^3 - 15 s^4 + 6 s^5`` of s clipped to [0, 1]."""
  s = jnp.clip(s, 0.0, 1.0)
  return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def rot_z(yaw: jax.Array) -> jax.Array:
  """[3, 3] rotation about world z."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  z, o = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def top_down(yaw: jax.Array) -> jax.Array:
  """[3, 3] tool frame pointing down, as the arm holds it when facing heading ``yaw``.

  ``rot_z(yaw) @ rot_y(pi)``: columns x = (-cos, -sin, 0) (back toward the base),
  y = (-sin, cos, 0) (the fingers' closing direction), z = (0, 0, -1) (approach).
  """
  return rot_z(yaw) @ jnp.diag(jnp.array([-1.0, 1.0, -1.0]))


def mat_to_quat(r: jax.Array) -> jax.Array:
  """[3, 3] rotation -> unit quaternion [4] (w, x, y, z), w >= 0; branch-free (jit-safe)."""
  chex.assert_shape(r, (3, 3))
  tr = jnp.trace(r)
  cands = jnp.stack(
    [
      jnp.array([1.0 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
      jnp.array(
        [r[2, 1] - r[1, 2], 1.0 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]
      ),
      jnp.array(
        [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1.0 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]]
      ),
      jnp.array(
        [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1.0 - r[0, 0] - r[1, 1] + r[2, 2]]
      ),
    ]
  )
  diag = jnp.array([tr, r[0, 0], r[1, 1], r[2, 2]])
  q = cands[jnp.argmax(diag)]
  q = q / jnp.linalg.norm(q)
  return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_to_mat(q: jax.Array) -> jax.Array:
  """Unit quaternion [4] (w, x, y, z) -> [3, 3] rotation."""
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.array(
    [
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
  )


def slerp(q0: jax.Array, q1: jax.Array, s: jax.Array) -> jax.Array:
  """Spherical interpolation of unit quaternions [4] along the shorter arc, s in [0, 1]."""
  dot = jnp.dot(q0, q1)
  q1 = jnp.where(dot < 0, -q1, q1)
  dot = jnp.abs(dot)
  theta = jnp.arccos(jnp.clip(dot, -1.0, 1.0))
  small = theta < 1e-4
  sin_t = jnp.where(small, 1.0, jnp.sin(theta))
  w0 = jnp.where(small, 1.0 - s, jnp.sin((1.0 - s) * theta) / sin_t)
  w1 = jnp.where(small, s, jnp.sin(s * theta) / sin_t)
  q = w0 * q0 + w1 * q1
  return q / jnp.linalg.norm(q)


def interp_pose(p0, r0, p1, r1, s):
  """Pose between (p0 [3], r0 [3, 3]) and (p1, r1) at fraction s (already time-scaled)."""
  p = p0 + (p1 - p0) * s
  r = quat_to_mat(slerp(mat_to_quat(r0), mat_to_quat(r1), s))
  return p, r


def wrap_angle(a: jax.Array, period: float = 2 * math.pi) -> jax.Array:
  """Maps an angle to [-period/2, period/2)."""
  return (a + period / 2) % period - period / 2


def yaw_of(r: jax.Array) -> jax.Array:
  """Heading of a frame's x axis projected on the floor."""
  return jnp.arctan2(r[1, 0], r[0, 0])
