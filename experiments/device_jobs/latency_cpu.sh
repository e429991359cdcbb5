# Issue 27's latency table over seeds 0-2 on a many-core host's CPU (JAX_PLATFORMS=cpu: C
# MuJoCo physics and XLA:CPU, as on a laptop; the GPU stays idle). At overlap 6 (S = 4) the
# delays d = 0..4 all fit. Each seed's table process (its Gaussian base run and its flow run,
# then every executor x delay x head) runs pinned to its own 5 cores; the last call
# aggregates the three seeds from the run folders' evaluation caches. Sourced by device_jobs.sh.
# 200 held-out episodes per cell, the runs' own evaluation included (its cache seeds the table)
LATENCY_FLAGS="overlap=6 eval-envs=200"
jobs_main() {
  export JAX_PLATFORMS=cpu
  local s
  for s in 0 1 2; do
    job latency_s$s 3000 taskset -c $((5 * s))-$((5 * s + 4)) python3 -m experiments.paper \
      latency --seeds $s --jobs 2 --out $R/latency --flags "$LATENCY_FLAGS" &
  done
  wait
  job latency_all 900 python3 -m experiments.paper latency --seeds 0,1,2 --out $R/latency \
    --flags "$LATENCY_FLAGS"
}
