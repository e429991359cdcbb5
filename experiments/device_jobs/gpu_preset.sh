# Issue 28's job list: the gpu preset end to end on arm_insert and arm_chain (physics=auto
# resolves to mjx on the GPU), then the throughput benchmarks. Sourced by device_jobs.sh.
jobs_main() {
  job arm_insert_gpu 1200 python3 -m cfjax.train --env=arm_insert --preset=gpu --out=$R/arm_insert_gpu
  job arm_chain_gpu 1500 python3 -m cfjax.train --env=arm_chain --preset=gpu --out=$R/arm_chain_gpu
  # throughput: MJX at B = 1k/8k/32k against C MuJoCo (mujoco.rollout on every core)
  job bench_env 600 python3 -m experiments.bench_env_throughput --envs arm_insert,arm_chain \
    --batch-sizes 1024,8192,32768 --physics mjx --out $B/bench_env_throughput
  # rollout / raw env at B = 4k and 32k, ARL at batch 1
  for e in arm_insert arm_chain; do
    job bench_rollout_$e 600 python3 -m experiments.bench_rollout --env $e --physics mjx \
      --batch-sizes 1,4096,32768 --out $B/bench_rollout_$e.json
  done
  # the MJX solver-option sweep
  for e in arm_insert arm_chain; do
    job mjx_config_$e 600 python3 -m experiments.mjx_config --env $e --out $B/mjx_config_$e
  done
}
