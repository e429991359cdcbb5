"""Data parallelism over every device JAX sees, with JAX's own sharding (docs/scaling.md).

cfjax spreads the env batch of a rollout and the sample batch of a training update along one
mesh axis, ``"data"``; parameters and optimizer state are replicated. Nothing here splits work
by hand: arrays carry a ``jax.sharding.NamedSharding``, the jitted functions stay the ones of
the single-device code, and XLA's SPMD partitioner splits the vmapped batch (jit's automatic
partitioning; ``jax.lax.with_sharding_constraint`` pins the sampled batch inside the BC and AWAC
updates, ``cfjax.bc.make_bc_update(..., mesh=mesh)``). No ``pmap``, no per-device loops.

One host, several GPUs::

  mesh = distributed.make_mesh()                       # all devices, axis "data"
  traj = distributed.sharded_rollout(rollout_fn, params, key, num_envs, mesh)
  update = bc.make_bc_update(policy, spec, config, mesh=mesh)
  state = distributed.replicate(state, mesh)           # params / optimizer state replicated
  demos = distributed.replicate(demos.as_jax(), mesh)  # the demonstrations too (small)
  state, metrics = update(state, demos, key)

Several hosts (one process per host, every process runs the same program)::

  distributed.initialize_distributed()   # before any other JAX call; see its docstring
  mesh = distributed.make_mesh()         # jax.devices() is now global: all hosts' devices
  # Either every process holds the same global array (keys, params, demonstrations):
  x = distributed.shard_batch(global_x, mesh)
  # or each process feeds only its rows (its local shard; process order along "data"):
  x = distributed.shard_local_batch(local_x, mesh)    # jax.make_array_from_process_local_data
  values = distributed.to_host(traj.success)          # gathers a global array on every host

Determinism: ``jax_threefry_partitionable`` (the default in this JAX) makes random bits
independent of how an array is sharded, so a rollout or an update on N devices draws the same
numbers as on one; results agree to float rounding (cross-device reductions sum in another
order).
"""

from __future__ import annotations

import os
from typing import Any

from cfjax import _platform

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from cfjax import compiled

DATA_AXIS = "data"


def _describe(devices) -> str:
  return ", ".join(f"{d.platform}:{d.id}" for d in devices)


def make_mesh(num_devices: int | None = None, axis_name: str = DATA_AXIS) -> Mesh:
  """A one-axis mesh over the first ``num_devices`` of ``jax.devices()``.

  Args:
    num_devices: how many devices; None or 0 = all (in a multi-process run, all devices of
      all processes).
    axis_name: the mesh axis the batch is split along.

  Returns:
    ``jax.sharding.Mesh`` of shape ``(num_devices,)`` with an automatic (``Auto``) axis, so
    jit's sharding propagation partitions whatever is not pinned.

  Raises:
    ValueError: ``num_devices`` is not an int >= 0, exceeds the devices that exist (the
      message lists them), or leaves a process of a multi-process run without a device.
  """
  if not isinstance(axis_name, str) or not axis_name:
    raise ValueError(f"axis_name must be a non-empty str, got {axis_name!r}")
  devices = jax.devices()
  if num_devices is None:
    num_devices = 0
  if (
    isinstance(num_devices, bool)
    or not isinstance(num_devices, (int, np.integer))
    or num_devices < 0
  ):
    raise ValueError(f"num_devices must be None or an int >= 0 (0 = all), got {num_devices!r}")
  num_devices = int(num_devices) or len(devices)
  if num_devices > len(devices):
    raise ValueError(
      f"num_devices={num_devices} requested but only {len(devices)} device(s) exist: "
      f"{_describe(devices)}. On CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N "
      f"(set before jax is imported) creates N host devices."
    )
  chosen = devices[:num_devices]
  if jax.process_count() > 1:
    missing = sorted(set(range(jax.process_count())) - {d.process_index for d in chosen})
    if missing:
      raise ValueError(
        f"num_devices={num_devices} leaves process(es) {missing} of this "
        f"{jax.process_count()}-process run without a device; every process must own part "
        f"of the mesh (use num_devices=None for all {len(devices)} devices)"
      )
  return Mesh(np.asarray(chosen), (axis_name,), axis_types=(AxisType.Auto,))


def _check_mesh(mesh) -> None:
  if not isinstance(mesh, Mesh):
    raise ValueError(f"mesh must be a jax.sharding.Mesh (make_mesh), got {type(mesh).__name__}")
  if len(mesh.axis_names) != 1:
    raise ValueError(f"cfjax.distributed needs a one-axis mesh, got axes {mesh.axis_names}")


def data_axis(mesh: Mesh) -> str:
  """The name of the mesh's (only) axis."""
  _check_mesh(mesh)
  return mesh.axis_names[0]


def data_sharding(mesh: Mesh) -> NamedSharding:
  """Leading axis split along the mesh axis, the rest replicated: ``P("data")``."""
  return NamedSharding(mesh, PartitionSpec(data_axis(mesh)))


def replicated(mesh: Mesh) -> NamedSharding:
  """Every device holds the whole array: ``P()``."""
  _check_mesh(mesh)
  return NamedSharding(mesh, PartitionSpec())


def check_batch_size(batch_size: int, mesh: Mesh, what: str = "batch") -> int:
  """Raises ``ValueError`` unless ``batch_size`` divides by the mesh's device count."""
  _check_mesh(mesh)
  num = mesh.size
  if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)):
    raise ValueError(f"{what} size must be an int, got {batch_size!r}")
  if batch_size < 1 or batch_size % num:
    below, above = (int(batch_size) // num) * num, (int(batch_size) // num + 1) * num
    hint = f"{below} or {above}" if below > 0 else f"{above}"
    raise ValueError(
      f"{what} size {int(batch_size)} does not divide by the device count {num} of the mesh "
      f"(axis {mesh.axis_names[0]!r}); use a multiple of {num}, e.g. {hint}"
    )
  return int(batch_size)


def _leading_sizes(tree) -> list[int]:
  sizes = []
  for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
    shape = np.shape(leaf)
    if len(shape) == 0:
      raise ValueError(
        f"cannot split a scalar along the batch axis: leaf "
        f"{jax.tree_util.keystr(path) or '<root>'} has shape ()"
      )
    sizes.append(shape[0])
  return sizes


def _put(tree, sharding: NamedSharding):
  # jax.device_put takes host values and jax.Arrays alike. With a sharding that spans several
  # processes, a host value must be the same global value on every process, and a global
  # jax.Array is resharded by a collective (every process makes the same call).
  return jax.device_put(tree, sharding)


def shard_batch(tree, mesh: Mesh):
  """Places every leaf with its leading (batch) axis split along the mesh axis.

  Args:
    tree: pytree of arrays ``[B, ...]`` (numpy or jax; in a multi-process run, the same
      global value on every process).
    mesh: from :func:`make_mesh`.

  Returns:
    The tree as ``jax.Array`` s with sharding ``P("data")``: device i holds rows
    ``[i B / N, (i + 1) B / N)``.

  Raises:
    ValueError: a leaf is a scalar, or its leading size does not divide by the device count
      (the message names both).
  """
  _check_mesh(mesh)
  for size in _leading_sizes(tree):
    check_batch_size(size, mesh)
  return _put(tree, data_sharding(mesh))


def shard_local_batch(tree, mesh: Mesh):
  """Assembles a global batch from each process's own rows (multi-host data loading).

  Every process passes its local rows ``[B_local, ...]``; the global array is ``[B_local *
  num_processes, ...]`` with the processes' rows in process order (each process's rows land
  on its own devices, nothing crosses hosts). In a single-process run this equals
  :func:`shard_batch`. Uses ``jax.make_array_from_process_local_data``.

  Raises:
    ValueError: a leaf is a scalar, or ``B_local`` does not divide by this process's device
      count in the mesh.
  """
  sharding = data_sharding(mesh)
  local = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
  for size in _leading_sizes(tree):
    if size < 1 or size % len(local):
      raise ValueError(
        f"local batch size {size} of process {jax.process_index()} does not divide by its "
        f"{len(local)} device(s) in the mesh; use a multiple of {len(local)}"
      )
  return jax.tree_util.tree_map(
    lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree
  )


def replicate(tree, mesh: Mesh):
  """Places a full copy of every leaf on every device of the mesh (params, optimizer state,
  keys, demonstrations). In a multi-process run each process passes the same value."""
  return _put(tree, replicated(mesh))


def constrain_batch(tree, mesh: Mesh):
  """Inside jit: ``with_sharding_constraint`` of every leaf's leading axis along ``data``."""
  return jax.lax.with_sharding_constraint(tree, data_sharding(mesh))


def constrain_replicated(tree, mesh: Mesh):
  """Inside jit: ``with_sharding_constraint`` of every leaf to replicated."""
  return jax.lax.with_sharding_constraint(tree, replicated(mesh))


def to_host(tree):
  """The tree as numpy on this host; a multi-process global array is gathered from all hosts
  (``multihost_utils.process_allgather``; every process must make the same call)."""

  def get(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
      if x.is_fully_replicated:  # every process already holds all of it
        return np.asarray(x.addressable_data(0))
      from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel

      return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))

  return jax.tree_util.tree_map(get, tree)


# ----------------------------------------------------------------------------------------------
# Several processes.

# Launchers whose environment JAX's jax.distributed.initialize() reads by itself (cluster
# auto-detection), with the variable that holds the number of processes.
_CLUSTER_SIZE_VARS = (("SLURM_NTASKS", "Slurm"), ("OMPI_COMM_WORLD_SIZE", "Open MPI"))


def _env_int(name: str, environ) -> int | None:
  text = environ.get(name)
  if text is None or text == "":
    return None
  try:
    return int(text)
  except ValueError:
    raise ValueError(f"environment variable {name}={text!r} must be an int") from None


def initialize_distributed(
  coordinator_address: str | None = None,
  num_processes: int | None = None,
  process_id: int | None = None,
  *,
  local_device_ids=None,
  environ=None,
) -> bool:
  """Joins a multi-process JAX run (``jax.distributed.initialize``) when there is one.

  Call it first thing, before any other JAX call (``jax.devices()`` included). Resolution:

  * explicit arguments win; then ``JAX_COORDINATOR_ADDRESS`` (read by JAX too),
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (cfjax's names, for hand-launched jobs);
  * with none of them, a Slurm or Open MPI job of more than one task is detected from its
    environment (``SLURM_NTASKS``, ``OMPI_COMM_WORLD_SIZE``) and ``jax.distributed.initialize()``
    is called without arguments, so that JAX's own cluster auto-detection fills them in;
  * otherwise (one process) nothing happens.

  Args:
    coordinator_address: ``host:port`` of process 0's coordinator service.
    num_processes: processes in the run.
    process_id: this process's index in ``[0, num_processes)``.
    local_device_ids: restricts this process to these local devices (JAX's argument).
    environ: the environment mapping to read (``os.environ`` by default).

  Returns:
    True when this process is part of a multi-process run (initialised now or before),
    False when the call was a no-op (single process).

  Raises:
    ValueError: inconsistent or incomplete arguments (the message says what is missing).
    RuntimeError: JAX's backend already started in this process (too late to join).
  """
  environ = os.environ if environ is None else environ
  if jax.distributed.is_initialized():
    return True
  coordinator_address = coordinator_address or environ.get("JAX_COORDINATOR_ADDRESS") or None
  if num_processes is None:
    num_processes = _env_int("JAX_NUM_PROCESSES", environ)
  if process_id is None:
    process_id = _env_int("JAX_PROCESS_ID", environ)
  for name, value, low in (("num_processes", num_processes, 1), ("process_id", process_id, 0)):
    if value is not None and (
      isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low
    ):
      raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
  cluster = None
  for var, launcher in _CLUSTER_SIZE_VARS:
    size = _env_int(var, environ)
    if size is not None and size > 1:
      cluster = (launcher, var, size)
      break
  explicit = (coordinator_address, num_processes, process_id)
  if num_processes == 1 or (all(v is None for v in explicit) and cluster is None):
    return False  # one process: nothing to join
  if cluster is None:
    missing = [
      name
      for name, value in zip(("coordinator_address", "num_processes", "process_id"), explicit)
      if value is None
    ]
    if missing:
      raise ValueError(
        f"a multi-process run outside Slurm / Open MPI needs coordinator_address, "
        f"num_processes and process_id (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        f"JAX_PROCESS_ID); missing: {', '.join(missing)}"
      )
  if num_processes is not None and process_id is not None and process_id >= num_processes:
    raise ValueError(f"process_id must be in [0, num_processes={num_processes}), got {process_id}")
  if _platform.jax_already_initialised():
    raise RuntimeError(
      "initialize_distributed must run before any JAX computation or jax.devices() call "
      "in this process (JAX's backend is already up); call it first thing in main()"
    )
  jax.distributed.initialize(
    coordinator_address=coordinator_address,
    num_processes=None if num_processes is None else int(num_processes),
    process_id=None if process_id is None else int(process_id),
    local_device_ids=local_device_ids,
  )
  return True


# ----------------------------------------------------------------------------------------------
# Rollouts.


@compiled.cached(maxsize=64)
def _reset_key_fn(mesh: Mesh, num_envs: int):
  """Jitted ``key -> (key_rest, reset_keys [num_envs, ...])``, the keys sharded along data."""

  def split(key):
    # Exactly RolloutFn.__call__'s split, so the same key gives the same episodes.
    key_reset, key_rest = jax.random.split(key)
    return key_rest, jax.random.split(key_reset, num_envs)

  return jax.jit(split, out_shardings=(replicated(mesh), data_sharding(mesh)))


def sharded_reset_keys(key: jax.Array, num_envs: int, mesh: Mesh):
  """The reset keys ``RolloutFn(params, key, num_envs)`` would draw, split along ``data``.

  Returns:
    ``(key_rest, reset_keys)``: the replicated key the rollout samples with, and the
    ``[num_envs, ...]`` reset keys with sharding ``P("data")`` (made on the devices, so this
    works unchanged when the mesh spans several processes).
  """
  check_batch_size(num_envs, mesh, "num_envs")
  return _reset_key_fn(mesh, int(num_envs))(replicate(key, mesh))


def sharded_rollout(
  rollout_fn,
  params,
  key: jax.Array,
  num_envs: int | None = None,
  mesh: Mesh | None = None,
  *,
  reset_keys=None,
):
  """Runs a jitted batched rollout with its env batch split over the mesh.

  Same episodes and numbers as ``rollout_fn(params, key, num_envs)`` on one device (to float
  rounding): the reset keys are built as :class:`cfjax.rollouts.RolloutFn` builds them and
  split along ``data``, the params and the sampling key are replicated, and the unchanged
  jitted rollout is called; XLA partitions the vmapped env batch from the keys' sharding (no
  ``in_shardings`` needed; docs/scaling.md has what was checked). The first sharded call
  traces and compiles the rollout once more (this JAX keys its trace cache on input
  shardings); later calls with the same shapes reuse it.

  Args:
    rollout_fn: a :class:`cfjax.rollouts.RolloutFn` (``make_rollout``), or anything called as
      ``fn(params, key, reset_keys=[B, ...]) -> Trajectory``.
    params: policy parameters (replicated here).
    key: PRNG key (as for ``rollout_fn``).
    num_envs: B, a multiple of the device count; or pass ``reset_keys``.
    mesh: from :func:`make_mesh` (None = all devices).
    reset_keys: ``[B, ...]`` explicit reset keys (the same episodes for several executors);
      ``key`` is then used only for sampling and jitter, as in ``RolloutFn``.

  Returns:
    The :class:`cfjax.rollouts.Trajectory`, its ``[B, ...]`` leaves sharded along ``data``
    (leaves that XLA proves equal across the batch, e.g. a constant instruction, may come
    back replicated: same values, no transfer).

  Raises:
    ValueError: neither or inconsistent ``num_envs`` / ``reset_keys``, or a batch that does
      not divide by the device count.
  """
  mesh = make_mesh() if mesh is None else mesh
  _check_mesh(mesh)
  if reset_keys is None:
    if num_envs is None:
      raise ValueError("sharded_rollout needs num_envs or reset_keys")
    key_rest, reset_keys = sharded_reset_keys(key, num_envs, mesh)
  else:
    if num_envs is not None and num_envs != np.shape(reset_keys)[0]:
      raise ValueError(
        f"num_envs={num_envs} disagrees with reset_keys of shape {tuple(np.shape(reset_keys))}"
      )
    reset_keys = shard_batch(reset_keys, mesh)
    key_rest = replicate(key, mesh)
  return rollout_fn(replicate(params, mesh), key_rest, reset_keys=reset_keys)


def is_batch_sharded(x: jax.Array, mesh: Mesh) -> bool:
  """True when ``x`` is split along its leading axis over every device of ``mesh``."""
  if not isinstance(x, jax.Array) or x.ndim == 0:
    return False
  return x.sharding.is_equivalent_to(data_sharding(mesh), x.ndim)


def batch_shardings(tree, mesh: Mesh) -> dict[str, bool]:
  """``{leaf path: is_batch_sharded}`` for every array leaf (a check for logs and tests)."""
  return {
    jax.tree_util.keystr(path): is_batch_sharded(leaf, mesh)
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
  }


def device_summary() -> dict[str, Any]:
  """Processes and devices this run sees (for logs and benchmark JSON)."""
  devices = jax.devices()
  return {
    "process_index": jax.process_index(),
    "process_count": jax.process_count(),
    "device_count": len(devices),
    "local_device_count": jax.local_device_count(),
    "platform": devices[0].platform,
    "device_kind": getattr(devices[0], "device_kind", devices[0].platform),
    "devices": _describe(devices),
  }


__all__ = [
  "DATA_AXIS",
  "make_mesh",
  "data_axis",
  "data_sharding",
  "replicated",
  "check_batch_size",
  "shard_batch",
  "shard_local_batch",
  "replicate",
  "constrain_batch",
  "constrain_replicated",
  "to_host",
  "initialize_distributed",
  "sharded_reset_keys",
  "sharded_rollout",
  "is_batch_sharded",
  "batch_shardings",
  "device_summary",
]
