# The README's seeds table and issue 26's factorial (seam-aware vs plain training x five
# executors, 5 seeds) at the checkout's commit, on a many-core host's CPU (JAX_PLATFORMS=cpu:
# C MuJoCo physics and XLA:CPU, as on a laptop; the GPU stays idle): 8 training runs at a time,
# each pinned to its own 2 cores, then the evaluations. Sourced by device_jobs.sh.
jobs_main() {
  export JAX_PLATFORMS=cpu
  job factorial 3000 python3 -m experiments.paper factorial --seeds 0,1,2,3,4 --jobs 8 \
    --cores-per-job 2 --out $R/paper-factorial \
    --flags "eval-executors=chunkflow,temporal_ensemble_stride,temporal_ensemble,latest,none"
}
