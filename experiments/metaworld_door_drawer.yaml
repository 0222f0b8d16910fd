# Trainer config of the Meta-World door/drawer comparison: one config for every policy, fixed before
# any result was seen. Sized for this project's 2-core CPU: 2x128 MLPs, 16 own + 16 shared rows
# per task per update, 4 sampled actions for the CQL logsumexp, raw 0/1 rewards (no shift: a
# -5 offset forces a large negative Q level before any goal signal matters), 20k updates,
# CUDS/CDS rescoring every 5k updates (3 rounds after round 0), 50 evaluation episodes per task.
actor_hidden: [128, 128]
critic_hidden: [128, 128]
batch_per_task: 32
n_sampled_actions: 4
steps: 20000
eval_every: 10000
eval_episodes: 50
checkpoint_every: 2000
log_every: 500
rescore_every: 5000
reward_scale: 1.0
reward_bias: 0.0
precision: fp32
weight_own_prob: 0.0
