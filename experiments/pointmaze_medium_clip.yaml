# Second config (v2): the same as pointmaze_medium.yaml plus target_clip. Chosen after the first config's runs
# showed the CQL value level drifting far below any attainable return (mean data Q -107 / -152
# at 20k updates with 0/1 rewards); the same for every policy.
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
target_clip: true
