"""Data-parallel scaling: rollout env-steps/s and BC updates/s on 1, 2, 4, 8 devices.

For every device count N in ``--devices`` (those that exist), on one machine in one run:

* rollout: the jitted chunked-policy rollout (``cfjax.make_rollout``, blend executor) with its
  env batch split over a mesh of N devices (``cfjax.distributed.sharded_rollout``);
  env steps/s = B * T / wall, B the global batch;
* BC: ``cfjax.bc.make_bc_update(..., mesh=mesh)`` (the sampled batch split along ``data``,
  params and optimizer state replicated); updates/s, and samples/s = updates/s * global batch.

``--partition auto,shard_map`` also times a prototype of the per-device rollout body that
docs/scaling.md proposes for ``cfjax.rollouts`` (``jax.shard_map`` over the env batch: no
cross-device sync inside MJX's solver loop).

Efficiency against linear scaling: ``throughput_N / (N * throughput_1)`` (env steps/s for the
rollout, samples/s for BC). ``--batch-per-device`` keeps the per-device batch fixed (weak
scaling, the default); ``--global-batch`` fixes the global batch (strong scaling). Wall times
are the best of ``--repeats`` calls after a first (compiling) call.

BC runs on synthetic demonstrations of the env's shapes (the update's cost does not depend on
the values), so no expert has to run.

On CPU, ``--host-devices N`` makes XLA expose N host devices; they share the same cores, so
CPU "scaling" measures the partitioning overhead, not a speed-up. Prints a Markdown table and
writes JSON naming the machine.

  python -m experiments.bench_scaling --host-devices 8          # CPU: overhead of 1..8 devices
  python -m experiments.bench_scaling --batch-per-device 4096 --bc-batch-per-device 1024  # GPUs
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time

from experiments import common  # (imports no jax: --host-devices sets XLA flags first)

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")

ROLLOUT_PARTITIONS = ("auto", "shard_map")
CPU_NOTE = (
  "CPU host devices (--xla_force_host_platform_device_count) share the same cores: "
  "these numbers measure the overhead of partitioning, not a speed-up."
)


def _parse_modes(text):
  modes = tuple(m.strip() for m in text.split(",") if m.strip())
  bad = [m for m in modes if m not in ROLLOUT_PARTITIONS]
  if not modes or bad:
    raise argparse.ArgumentTypeError(f"--partition takes auto and/or shard_map, got {text!r}")
  return modes


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    description="Rollout and BC throughput on 1, 2, 4, 8 devices (data parallel).",
    formatter_class=argparse.ArgumentDefaultsHelpFormatter,
  )
  parser.add_argument("--env", default="arm_reach", help="environment (envs.make)")
  parser.add_argument(
    "--devices",
    type=common.parse_ints,
    default=(1, 2, 4, 8),
    help="device counts to measure (those above jax.device_count() are skipped)",
  )
  parser.add_argument(
    "--host-devices",
    type=int,
    default=0,
    help="on CPU, expose this many host devices (sets XLA_FLAGS before jax "
    "starts); 0 leaves XLA_FLAGS alone",
  )
  batch = parser.add_mutually_exclusive_group()
  batch.add_argument(
    "--batch-per-device",
    type=int,
    default=None,
    help="rollout envs per device (weak scaling; default 32)",
  )
  batch.add_argument(
    "--global-batch", type=int, default=None, help="rollout envs in total (strong scaling)"
  )
  bc_batch = parser.add_mutually_exclusive_group()
  bc_batch.add_argument(
    "--bc-batch-per-device",
    type=int,
    default=None,
    help="BC window pairs per device (weak scaling; default 32)",
  )
  bc_batch.add_argument(
    "--bc-global-batch", type=int, default=None, help="BC window pairs in total (strong scaling)"
  )
  parser.add_argument("--horizon", type=int, default=20, help="rollout control steps T")
  parser.add_argument("--hidden", default="256,256", help="policy MLP widths")
  parser.add_argument("--chunk-len", type=int, default=10, help="L")
  parser.add_argument("--overlap", type=int, default=8, help="O")
  parser.add_argument("--history", type=int, default=4, help="p")
  parser.add_argument(
    "--bc-updates", type=int, default=20, help="BC updates fused in one jitted call"
  )
  parser.add_argument("--repeats", type=int, default=3, help="timed calls (best is reported)")
  parser.add_argument(
    "--partition",
    type=_parse_modes,
    default=("auto",),
    help="rollout partitioning, comma separated: auto (jit's SPMD "
    "partitioning, cfjax.distributed.sharded_rollout) and/or shard_map (a "
    "per-device rollout body: the proposed RolloutFn option)",
  )
  parser.add_argument("--skip-rollout", action="store_true")
  parser.add_argument("--skip-bc", action="store_true")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument(
    "--out", default="", help="JSON path (default experiments/results/scaling-<platform>.json)"
  )
  return parser


def configure_host_devices(count: int) -> None:
  """Adds ``--xla_force_host_platform_device_count`` to XLA_FLAGS (before jax starts)."""
  if count <= 0:
    return
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_force_host_platform_device_count" in flags:
    raise SystemExit(
      f"XLA_FLAGS already sets the host device count ({flags!r}); drop --host-devices or that flag"
    )
  os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def _timed(fn, repeats):
  """(first call seconds, best of ``repeats`` seconds); ``fn()`` returns what to wait on."""
  import jax  # pylint: disable=import-outside-toplevel

  start = time.perf_counter()
  jax.block_until_ready(fn())
  first = time.perf_counter() - start
  best = float("inf")
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn())
    best = min(best, time.perf_counter() - start)
  return first, best


def _timed_interleaved(fns: dict, repeats):
  """``{name: (first call s, best of repeats s)}``; the timed calls alternate between the
  functions, so that load from other processes hits them alike."""
  import jax  # pylint: disable=import-outside-toplevel

  out = {}
  for name, fn in fns.items():
    start = time.perf_counter()
    jax.block_until_ready(fn())
    out[name] = [time.perf_counter() - start, float("inf")]
  for _ in range(repeats):
    for name, fn in fns.items():
      start = time.perf_counter()
      jax.block_until_ready(fn())
      out[name][1] = min(out[name][1], time.perf_counter() - start)
  return {name: tuple(v) for name, v in out.items()}


def machine_info() -> dict:
  """``experiments.common.machine_info`` plus the device summary and XLA flags."""
  from cfjax import distributed  # pylint: disable=import-outside-toplevel

  return {
    **common.machine_info(),
    **distributed.device_summary(),
    "node": platform.node(),
    "cpu_count": os.cpu_count(),
    "xla_flags": os.environ.get("XLA_FLAGS", ""),
  }


def _global(per_device, total, default_per_device, n):
  if total is not None:
    return total
  return (default_per_device if per_device is None else per_device) * n


def bench_rollout(args, counts, policy, params, env, spec):
  """Rollout rows per device count, every mode of ``--partition`` timed interleaved."""
  import jax  # pylint: disable=import-outside-toplevel
  from jax.sharding import PartitionSpec as P  # pylint: disable=import-outside-toplevel
  from cfjax import chunking, distributed, rollouts  # pylint: disable=import-outside-toplevel

  fn = rollouts.make_rollout(
    env,
    policy,
    chunking.make_executor("blend", spec),
    horizon=args.horizon,
  )
  rows = {}
  for n in counts:
    mesh = distributed.make_mesh(n)
    batch = _global(args.batch_per_device, args.global_batch, 32, n)
    distributed.check_batch_size(batch, mesh, "rollout batch")
    key = jax.random.PRNGKey(args.seed)
    calls = {}
    for mode in args.partition:
      if mode == "auto":  # cfjax.distributed.sharded_rollout: jit's SPMD partitioning
        calls[mode] = functools.partial(distributed.sharded_rollout, fn, params, key, batch, mesh)
      else:
        # Prototype of the proposed RolloutFn option (docs/scaling.md): each device runs the
        # rollout body on its own envs (no cross-device while-loop predicate). Exact only for
        # deterministic rollouts without jitter (the sampling keys are split per batch).
        axis = distributed.data_axis(mesh)
        local = jax.jit(
          jax.shard_map(
            fn._run,
            mesh=mesh,  # pylint: disable=protected-access
            in_specs=(P(), P(axis), P()),
            out_specs=P(axis),
            check_vma=False,
          )
        )
        key_rest, reset_keys = distributed.sharded_reset_keys(key, batch, mesh)
        calls[mode] = functools.partial(
          local, distributed.replicate(params, mesh), reset_keys, key_rest
        )
    timings = _timed_interleaved(
      {m: (lambda c=c: c().actions) for m, c in calls.items()}, args.repeats
    )
    rows[n] = {"rollout_batch": batch}
    for mode, (first, best) in timings.items():
      suffix = "" if mode == "auto" else f"_{mode}"
      rows[n].update(
        {
          f"rollout_first_s{suffix}": first,
          f"rollout_wall_s{suffix}": best,
          f"env_steps_per_s{suffix}": batch * args.horizon / best,
          f"rollout_batch_sharded{suffix}": bool(
            distributed.is_batch_sharded(calls[mode]().actions, mesh)
          ),
        }
      )
      print(
        f"  rollout ({mode}) N={n} B={batch}: {batch * args.horizon / best:,.0f} env "
        f"steps/s (first call {first:.1f} s)",
        flush=True,
      )
  return rows


def synthetic_demos(env, num_episodes, steps, seed):
  import numpy as np  # pylint: disable=import-outside-toplevel
  from cfjax import data  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(seed)
  vocab = len(getattr(env, "vocab", ())) or 8
  return data.make_demo_set(
    rng.normal(size=(num_episodes, steps, env.observation_size)).astype(np.float32),
    rng.uniform(-1, 1, size=(num_episodes, steps, env.action_size)).astype(np.float32),
    rng.integers(1, vocab, size=(num_episodes, env.instruction_length)).astype(np.int32),
    np.full((num_episodes,), steps, np.int32),
    np.ones((num_episodes,), bool),
    env_name=f"synthetic-{getattr(env, 'name', 'env')}",
  )


def bench_bc(args, counts, policy, env, spec):
  import jax  # pylint: disable=import-outside-toplevel
  from cfjax import bc, distributed  # pylint: disable=import-outside-toplevel

  demos = synthetic_demos(
    env, 64, max(int(getattr(env, "horizon", 50)), spec.L + spec.S + 1), args.seed
  ).as_jax()
  rows = {}
  for n in counts:
    mesh = distributed.make_mesh(n)
    batch = _global(args.bc_batch_per_device, args.bc_global_batch, 32, n)
    config = bc.BCConfig(batch_size=batch, updates_per_call=args.bc_updates)
    update = bc.make_bc_update(policy, spec, config, mesh=mesh)
    holder = {
      "state": distributed.replicate(
        bc.init_bc_state(policy, jax.random.PRNGKey(args.seed), config), mesh
      )
    }
    demos_m = distributed.replicate(demos, mesh)
    key = distributed.replicate(jax.random.PRNGKey(args.seed + 1), mesh)

    def call(holder=holder, update=update, demos_m=demos_m, key=key):
      holder["state"], metrics = update(holder["state"], demos_m, key)  # the state is donated
      return metrics["bc/loss"]

    first, best = _timed(call, args.repeats)
    rows[n] = {
      "bc_batch": batch,
      "bc_first_s": first,
      "bc_wall_s": best,
      "bc_updates_per_s": args.bc_updates / best,
      "bc_samples_per_s": args.bc_updates * batch / best,
    }
    print(
      f"  bc N={n} B={batch}: {rows[n]['bc_updates_per_s']:.1f} updates/s "
      f"(first call {first:.1f} s)",
      flush=True,
    )
  return rows


def efficiencies(rows: dict, key: str) -> None:
  """Adds ``<key>_efficiency`` = throughput_N / (N * throughput_1) to every row with ``key``."""
  base = rows.get(1, {}).get(key)
  for n, row in rows.items():
    if key in row:
      row[f"{key}_efficiency"] = row[key] / (n * base) if base else float("nan")


def markdown(rows: dict, note: str) -> str:
  """The table; a shard_map column pair appears when that mode was measured."""
  shard_map = any("env_steps_per_s_shard_map" in row for row in rows.values())
  head = ["devices", "rollout B", "env steps/s", "eff."]
  keys = [
    ("rollout_batch", "d"),
    ("env_steps_per_s", ",.0f"),
    ("env_steps_per_s_efficiency", ".2f"),
  ]
  if shard_map:
    head += ["env steps/s (shard_map)", "eff."]
    keys += [("env_steps_per_s_shard_map", ",.0f"), ("env_steps_per_s_shard_map_efficiency", ".2f")]
  head += ["BC B", "BC updates/s", "BC samples/s", "eff."]
  keys += [
    ("bc_batch", "d"),
    ("bc_updates_per_s", ",.1f"),
    ("bc_samples_per_s", ",.0f"),
    ("bc_samples_per_s_efficiency", ".2f"),
  ]
  lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
  for n in sorted(rows):
    row = rows[n]
    cells = [str(n)] + [format(row[k], spec) if k in row else "-" for k, spec in keys]
    lines.append("| " + " | ".join(cells) + " |")
  if note:
    lines += ["", f"Note: {note}"]
  return "\n".join(lines)


def main(argv=None) -> dict:
  args = build_parser().parse_args(argv)
  configure_host_devices(args.host_devices)
  import cfjax  # noqa: F401  pylint: disable=import-outside-toplevel,unused-import
  import jax  # pylint: disable=import-outside-toplevel
  import envs  # pylint: disable=import-outside-toplevel
  from cfjax import chunking, networks  # pylint: disable=import-outside-toplevel

  counts = [n for n in args.devices if n <= jax.device_count()]
  skipped = [n for n in args.devices if n > jax.device_count()]
  if not counts:
    raise SystemExit(
      f"none of --devices {args.devices} fit the {jax.device_count()} device(s) here"
    )
  machine = machine_info()
  on_cpu = machine["platform"] == "cpu"
  note = CPU_NOTE if on_cpu and max(counts) > 1 else ""
  print(
    f"devices: {machine['devices']} (measuring N = {counts}"
    + (f"; skipped {skipped}: not enough devices" if skipped else "")
    + ")",
    flush=True,
  )
  if note:
    print(f"note: {note}", flush=True)

  env = envs.make(args.env)
  spec = chunking.ChunkSpec(args.chunk_len, args.overlap)
  hidden = tuple(int(h) for h in args.hidden.split(",") if h.strip())
  net = networks.NetworkConfig(L=spec.L, p=args.history, hidden_sizes=hidden)
  policy = networks.make_policy(net, env.observation_size, env.action_size, env.vocab)
  params = policy.init(jax.random.PRNGKey(args.seed))

  rows = {n: {"devices": n} for n in counts}
  if not args.skip_rollout:
    for n, row in bench_rollout(args, counts, policy, params, env, spec).items():
      rows[n].update(row)
    efficiencies(rows, "env_steps_per_s")
    efficiencies(rows, "env_steps_per_s_shard_map")
  if not args.skip_bc:
    for n, row in bench_bc(args, counts, policy, env, spec).items():
      rows[n].update(row)
    efficiencies(rows, "bc_samples_per_s")

  table = markdown(rows, note)
  print()
  print(
    f"{args.env}, T={args.horizon}, L={spec.L}, O={spec.O}, p={args.history}, "
    f"hidden={hidden}, {machine['device_kind']} x{machine['device_count']} "
    f"({machine['node']}, {machine['cpu_count']} CPUs)"
  )
  print(table)
  result = {
    "machine": machine,
    "note": note,
    "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
    "scaling": {
      "rollout": "strong (fixed global batch)"
      if args.global_batch
      else "weak (fixed per-device batch)",
      "bc": "strong (fixed global batch)"
      if args.bc_global_batch
      else "weak (fixed per-device batch)",
    },
    "rows": [rows[n] for n in sorted(rows)],
    "skipped_device_counts": skipped,
    "markdown": table,
  }
  out = args.out or os.path.join(
    ROOT, "experiments", "results", f"scaling-{machine['platform']}.json"
  )
  out = common.write_outputs(out, result, table + "\n")  # OUT.json and OUT.md
  print(f"\nwrote {out} and its .md")
  return result


if __name__ == "__main__":
  main()
