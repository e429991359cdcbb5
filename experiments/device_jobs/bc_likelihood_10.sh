# Issue 26's open goal: the BC likelihood at 10 seeds (nll, beta_nll at beta = 0.5 and 0.7), BC
# only, `cpu` preset, on a many-core host's CPU (JAX_PLATFORMS=cpu: C MuJoCo physics and
# XLA:CPU, as on a laptop; the GPU stays idle), 8 runs at a time, each pinned to its own 2
# cores; then each run's gradient shares at its BC checkpoint. Sourced by device_jobs.sh.
jobs_main() {
  export JAX_PLATFORMS=cpu
  job bc_likelihood 3000 python3 -m experiments.seeds --seeds 0,1,2,3,4,5,6,7,8,9 \
    --config "nll:bc-loss=nll" --config "beta05:bc-loss=beta_nll bc-beta=0.5" \
    --config "beta07:bc-loss=beta_nll bc-beta=0.7" \
    --flags "env=arm_insert awac-iters=0 eval-executors=chunkflow" \
    --jobs 8 --cores-per-job 2 --out $R/bc_likelihood_10
  local c
  for c in nll beta05 beta07; do
    job loss_balance_$c 900 python3 -m experiments.loss_balance \
      $R/bc_likelihood_10/$c/s* --batches 4 --out $R/bc_likelihood_10/loss_balance_$c &
  done
  wait
}
