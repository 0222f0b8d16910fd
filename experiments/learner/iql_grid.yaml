# Grid protocol (fixed from the none/all probes of iql_2x256.yaml): IQL (reference settings: expectile 0.7, temperature 3, weight clip 100, all
# learning rates 3e-4) at the same networks and batch as cql_2x256.yaml.
algorithm: iql
actor_hidden: [256, 256]
critic_hidden: [256, 256]
batch_per_task: 128
actor_lr: 0.0003
critic_lr: 0.0003
iql_expectile: 0.7
iql_temperature: 3.0
target_clip: true
layer_norm: false
# auto: bf16 on CUDA and on CPUs with bf16 units (where the grids ran bf16), fp32 elsewhere (bf16 is
# emulated there, 0.11x fp32); an execution setting the trainer resumes across.
precision: auto
# compile changes no learning setting (the trainer resumes across it): on for seeds started from
# 2026-12-15, after `benchmarks/bench_grid.py --shape iql-grid --runs 5` timed bf16 + compile at
# 1.50x bf16 for this config's update (earlier seeds ran without it).
compile: true
steps: 20000
eval_every: 5000
eval_episodes: 50
checkpoint_every: 5000
log_every: 500
rescore_every: 5000
weight_own_prob: 0.0
