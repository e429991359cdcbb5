# Issue 27's flow-head variants beside the Gaussian head (seeds $FLOW_SEEDS, default 0-2), on
# a many-core host's CPU (JAX_PLATFORMS=cpu: C MuJoCo physics and XLA:CPU, as on a laptop; the
# GPU stays idle): the README's first command per configuration (BC, AWAC, evaluation under
# the blend), 8 runs at a time, each pinned to its own 2 cores, seed-major (an interrupted list
# leaves whole seeds; a second start with more seeds runs only the runs not yet finished).
# Sourced by device_jobs.sh.
jobs_main() {
  export JAX_PLATFORMS=cpu
  job flow_variants 3000 python3 -m experiments.seeds --seeds ${FLOW_SEEDS:-0,1,2} --jobs 8 \
    --cores-per-job 2 --out $R/flow-variants \
    --flags "env=arm_insert eval-executors=chunkflow" \
    --config "gaussian:policy-head=gaussian" \
    --config "flow:policy-head=flow" \
    --config "flow_res:policy-head=flow flow-trunk=residual" \
    --config "flow_beta:policy-head=flow flow-time-dist=beta"
}
