"""Rollout throughput and ARL benchmark (the guard on the rollout's loop structure).

For each batch size B it measures, in one run on one machine:

* per physics backend (``--physics``: MJX, or C MuJoCo through the env's host callback; a
  column of the table), everything below;
* raw env stepping: ``vmap(env.step)`` with a fixed action sequence in one flat ``lax.scan``
  (``cfjax.env_steps.raw_env_rollout``), env steps/s = B * T / wall. The fixed sequence is the
  one the (first) rollout applied, replayed from the same reset keys, so that both runs
  integrate the same trajectory (MJX's solver cost depends on the state);
* the full rollout (policy + executor + env) for each loop structure asked for, env steps/s and
  the ratio rollout / raw (1.0 = the policy and executor are free): the library's loops
  (``cfjax.rollouts.LOOPS``: ``flat``, ``host``; ``cfjax.make_rollout``) and two kept here for
  profiling, built from ``cfjax.rollouts.RolloutFn``'s step pieces (:func:`make_period_rollout`):
  ``unrolled``, a ``lax.scan`` over query periods with the period's steps unrolled in Python,
  and ``nested``, a scan over periods with a nested ``lax.scan`` over the steps (the structure
  docs/design.md §5 warns about on GPUs; measurements in docs/rollout.md);
* ARL (``cfjax.timing.arl``): wall time of the jitted policy call per executed action, at
  batch 1 (deployment latency) and at batch B (the latency every stream sees in the batched
  rollout; divide by B for the amortised compute).

Prints a Markdown table and writes JSON naming the machine. Usable unchanged on a GPU
(``--batch-sizes 1,1024,4096,16384,65536``).

  python -m experiments.bench_rollout                       # CPU defaults: B = 1, 1024, 4096
  python -m experiments.bench_rollout --loops flat,unrolled --horizon 20 --batch-sizes 256
"""

from __future__ import annotations

import argparse
import os
import platform
import time


import cfjax  # noqa: F401  (XLA flags before jax)
import chex
import jax
import jax.numpy as jnp
from flax import struct

from cfjax import chunking, evaluation, networks, rollouts, timing
from cfjax import env_steps
from experiments import common

PERIOD_LOOPS = ("unrolled", "nested")  # profiling only: built here, not in the library
LOOPS = rollouts.LOOPS + PERIOD_LOOPS


def _timed(fn, *args, repeats):
  """(compile+first-run seconds, best of ``repeats`` wall seconds, first output)."""
  start = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  first = time.perf_counter() - start
  best = float("inf")
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - start)
  return first, best, out


def period_loop(rollout: rollouts.RolloutFn, params, carry, key, nested: bool):
  """Scan over query periods; the period's steps unrolled in Python or a nested scan.

  Same contract as the library's flat loop: ``-> (carry, queries, outs)``, time-major records
  for :meth:`cfjax.rollouts.RolloutFn.trajectory`. A horizon that is not a multiple of the
  query period ends with one more query and the remaining steps.
  """
  P = rollout.query_period
  num_full, rest = divmod(rollout.horizon, P)

  def steps(carry, t0, n):
    if nested:
      return jax.lax.scan(
        lambda c, i: rollout.act_and_step(c, t0 + i, key), carry, jnp.arange(n, dtype=jnp.int32)
      )
    outs = []
    for i in range(n):
      carry, out = rollout.act_and_step(carry, t0 + i, key)
      outs.append(out)
    return carry, jax.tree.map(lambda *xs: jnp.stack(xs), *outs)

  def period(carry, k):
    t0 = k * P
    carry, q = rollout.query(params, carry, t0, key)
    carry, s = steps(carry, t0, P)
    return carry, (q, s)

  queries, step_outs = [], []
  if num_full:
    carry, (q, s) = jax.lax.scan(period, carry, jnp.arange(num_full, dtype=jnp.int32))
    queries.append(q)
    step_outs.append(jax.tree.map(lambda x: x.reshape((num_full * P,) + x.shape[2:]), s))
  if rest:
    t0 = jnp.asarray(num_full * P, jnp.int32)
    carry, q = rollout.query(params, carry, t0, key)
    queries.append(jax.tree.map(lambda x: x[None], q))
    carry, s = steps(carry, t0, rest)
    step_outs.append(s)
  cat = lambda *xs: jnp.concatenate(xs, axis=0)  # noqa: E731
  return carry, jax.tree.map(cat, *queries), jax.tree.map(cat, *step_outs)


def make_period_rollout(env, policy, executor, *, horizon, nested, **kwargs):
  """A jitted rollout over query periods: ``fn(params, key, reset_keys=[B, 2]) -> Trajectory``.

  ``nested=False`` is the ``unrolled`` loop (no cond; the env step is traced ``query_period``
  times, so compile time grows with the stride), ``nested=True`` the ``nested`` one. Both give
  the trajectories of the library's loops; ``kwargs`` as :func:`cfjax.rollouts.make_rollout`.
  """
  base = rollouts.make_rollout(env, policy, executor, horizon=horizon, **kwargs)

  @jax.jit
  def run(params, reset_keys, key):
    chex.assert_rank(reset_keys, 2)
    env_state = jax.vmap(env.reset)(reset_keys)
    carry = base.init_carry(env_state, reset_keys.shape[0])
    carry, queries, outs = period_loop(base, params, carry, key, nested)
    return base.trajectory(carry, queries, outs, carry.env_state.obs)

  def fn(params, key, *, reset_keys):
    return run(
      params, rollouts.raw_key(reset_keys, "reset_keys", batched=True), rollouts.raw_key(key, "key")
    )

  return fn


def make_loop_rollout(env, policy, executor, *, loop, **kwargs):
  """The rollout of one of :data:`LOOPS`, called as ``fn(params, key, reset_keys=[B, 2])``."""
  if loop in rollouts.LOOPS:
    return rollouts.make_rollout(env, policy, executor, loop=loop, **kwargs)
  if loop in PERIOD_LOOPS:
    return make_period_rollout(env, policy, executor, nested=loop == "nested", **kwargs)
  raise ValueError(f"loop must be one of {LOOPS}, got {loop!r}")


def machine_info():
  """``experiments.common.machine_info`` plus the fields this benchmark's table names."""
  dev = jax.devices()[0]
  return {
    **common.machine_info(),
    "node": platform.node(),
    "platform": dev.platform,
    "device_kind": getattr(dev, "device_kind", str(dev)),
    "num_devices": jax.device_count(),
    "cpu_count": os.cpu_count(),
    "xla_flags": os.environ.get("XLA_FLAGS", ""),
  }


@struct.dataclass
class _PMState:
  pipeline_state: jax.Array
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict


class PointMass:
  """Cheap analytic env (A-dim double integrator to a random target) that exposes the
  rollout's own overhead (policy, executor, loop) where MJX physics would hide it."""

  action_size = 7
  observation_size = 21
  control_hz = 10.0
  horizon = 50
  instruction_length = 4
  vocab = ("<pad>", "reach")

  def reset(self, rng):
    target = jax.random.uniform(rng, (self.action_size,), minval=-1.0, maxval=1.0)
    x = jnp.zeros((2, self.action_size))
    info = {
      "instruction": jnp.asarray([1, 0, 0, 0], jnp.int32),
      "success": jnp.zeros(()),
      "step": jnp.zeros((), jnp.int32),
      "target": target,
    }
    return _PMState(
      pipeline_state=x,
      obs=self._obs(x, target),
      reward=jnp.zeros(()),
      done=jnp.zeros(()),
      metrics={"dist": jnp.linalg.norm(target)},
      info=info,
    )

  @staticmethod
  def _obs(x, target):
    return jnp.concatenate([x[0], x[1], target - x[0]])

  def step(self, state, action):
    pos, vel = state.pipeline_state
    vel = 0.9 * vel + 0.1 * jnp.clip(action, -1.0, 1.0)
    pos = pos + 0.1 * vel
    target = state.info["target"]
    dist = jnp.linalg.norm(target - pos)
    success = jnp.maximum(state.info["success"], (dist < 0.05).astype(jnp.float32))
    step = state.info["step"] + 1
    info = dict(state.info, success=success, step=step)
    x = jnp.stack([pos, vel])
    return _PMState(
      pipeline_state=x,
      obs=self._obs(x, target),
      reward=-dist,
      done=(step >= self.horizon).astype(jnp.float32),
      metrics={"dist": dist},
      info=info,
    )


def make_env(name, physics: str = "auto"):
  if name == "pointmass":
    return PointMass()
  import envs  # pylint: disable=import-outside-toplevel

  return envs.make(name, physics=physics)


def run(args):
  """The rows of every ``--physics`` backend (one for the analytic point mass)."""
  backends = ["-"] if args.env == "pointmass" else [b for b in args.physics.split(",") if b]
  results = [run_backend(args, physics) for physics in backends]
  out = results[0]
  out["setup"]["physics"] = backends
  out["rows"] = [row for r in results for row in r["rows"]]
  return out


def run_backend(args, physics: str):
  env = make_env(args.env, physics)
  horizon = args.horizon or env.horizon
  spec = chunking.ChunkSpec(L=args.L, O=args.O, d=args.d)
  executor = chunking.make_executor(args.executor, spec)
  config = networks.NetworkConfig(
    L=args.L, p=args.p, hidden_sizes=common.parse_ints(args.hidden), trunk=args.trunk
  )
  policy = networks.make_policy(config, env.observation_size, env.action_size, env.vocab)
  params = policy.init(jax.random.PRNGKey(0))
  raw_fn = env_steps.raw_env_rollout(env, horizon)
  loops = tuple(x for x in args.loops.split(",") if x)
  rollout_fns = {
    loop: make_loop_rollout(env, policy, executor, horizon=horizon, loop=loop) for loop in loops
  }
  arl_spec = evaluation.metrics_spec(executor)
  policy_call = jax.jit(policy.apply)

  def arl_at(batch):
    obs = jnp.zeros((batch, env.observation_size))
    hist = jnp.zeros((batch, args.p, env.action_size))
    mask = jnp.ones((batch, args.p))
    tokens = jnp.ones((batch, env.instruction_length), jnp.int32)
    times = timing.time_policy_calls(
      policy_call, (params, obs, hist, mask, tokens), n=args.arl_calls, warmup=2
    )
    return timing.arl(times, arl_spec)

  arl_batch1 = arl_at(1)
  rows = []
  for batch in common.parse_ints(args.batch_sizes):
    reset_keys = jax.random.split(jax.random.PRNGKey(1), batch)
    key = jax.random.PRNGKey(2)
    row = {"physics": getattr(env, "backend", "-"), "batch": batch, "horizon": horizon}
    applied = None
    for loop, fn in rollout_fns.items():
      compile_s, wall, traj = _timed(
        lambda p, k, r, fn=fn: fn(p, k, reset_keys=r), params, key, reset_keys, repeats=args.repeats
      )
      row[f"{loop}_steps_per_s"] = batch * horizon / wall
      row[f"{loop}_compile_s"] = compile_s
      row[f"{loop}_wall_s"] = wall
      if applied is None:
        applied = traj.applied_actions
      del traj
    # Raw stepping replays the actions the rollout applied: MJX's solver cost depends on the
    # state (contacts, iterations), so the baseline must see the same trajectory.
    actions = jnp.swapaxes(applied, 0, 1)  # [T, B, A]
    raw_compile, raw_wall, _ = _timed(raw_fn, reset_keys, actions, repeats=args.repeats)
    raw_sps = batch * horizon / raw_wall
    row.update(raw_steps_per_s=raw_sps, raw_compile_s=raw_compile, raw_wall_s=raw_wall)
    for loop in rollout_fns:
      row[f"{loop}_ratio"] = row[f"{loop}_steps_per_s"] / raw_sps
    row["arl_batch1_ms"] = 1e3 * arl_batch1
    row["arl_batchB_ms"] = 1e3 * (arl_batch1 if batch == 1 else arl_at(batch))
    rows.append(row)
    print(
      f"B={batch}: " + ", ".join(f"{k}={v:.4g}" for k, v in row.items() if isinstance(v, float)),
      flush=True,
    )
  return {
    "machine": machine_info(),
    "setup": {
      "env": args.env,
      "executor": executor.config(),
      "horizon": horizon,
      "policy": config.to_dict(),
      "param_count": networks.param_count(params),
      "repeats": args.repeats,
      "arl_calls": args.arl_calls,
      "loops": loops,
    },
    "rows": rows,
  }


def to_markdown(result):
  loops = result["setup"]["loops"]
  head = ["physics", "B", "raw env steps/s"]
  for loop in loops:
    head += [f"{loop} steps/s", f"{loop} / raw", f"{loop} compile s"]
  head += ["ARL B=1 (ms)", "ARL B (ms)"]
  lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
  for r in result["rows"]:
    cells = [r["physics"], str(r["batch"]), f"{r['raw_steps_per_s']:.4g}"]
    for loop in loops:
      cells += [
        f"{r[f'{loop}_steps_per_s']:.4g}",
        f"{r[f'{loop}_ratio']:.3f}",
        f"{r[f'{loop}_compile_s']:.1f}",
      ]
    cells += [f"{r['arl_batch1_ms']:.4f}", f"{r['arl_batchB_ms']:.4f}"]
    lines.append("| " + " | ".join(cells) + " |")
  m = result["machine"]
  s = result["setup"]
  lines.append("")
  lines.append(
    f"Machine: {m['device_kind']} ({m['platform']}, {m['cpu_count']} CPUs, "
    f"node {m['node']}); env {s['env']}, executor {s['executor']}, T={s['horizon']}, "
    f"policy {s['policy']['trunk']} {s['policy']['hidden_sizes']} "
    f"({s['param_count']} params)."
  )
  return "\n".join(lines)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument(
    "--env",
    default="arm_reach",
    help="an envs.make name, or 'pointmass' (analytic, loop overhead only)",
  )
  parser.add_argument(
    "--physics",
    default="mjx,mujoco",
    help="comma list of env physics backends (the env option; MJX or C MuJoCo through the "
    "host callback), each measured with its own raw-env baseline",
  )
  parser.add_argument("--executor", default="blend", choices=chunking.kind_names())
  parser.add_argument("--L", type=int, default=10)
  parser.add_argument("--O", type=int, default=8)
  parser.add_argument("--d", type=int, default=0)
  parser.add_argument("--p", type=int, default=4)
  parser.add_argument("--hidden", default="256,256")
  parser.add_argument("--trunk", default="mlp", choices=("mlp", "transformer"))
  parser.add_argument("--horizon", type=int, default=0, help="control steps (0: env.horizon)")
  parser.add_argument("--batch-sizes", default="1,1024,4096")
  parser.add_argument("--loops", default="flat", help=f"comma list of {LOOPS}")
  parser.add_argument("--repeats", type=int, default=2)
  parser.add_argument("--arl-calls", type=int, default=50)
  parser.add_argument(
    "--out",
    default="",
    help="JSON path (default: experiments/results/bench_rollout_<platform>.json)",
  )
  args = parser.parse_args(argv)
  result = run(args)
  md = to_markdown(result)
  print(md)
  out = args.out or os.path.join(
    os.path.dirname(os.path.abspath(__file__)),
    "results",
    f"bench_rollout_{result['machine']['platform']}.json",
  )
  result["markdown"] = md
  out = common.write_outputs(out, result, md + "\n")  # OUT.json and OUT.md
  print(f"wrote {out} and its .md")


if __name__ == "__main__":
  main()
