# The paper's learner at the size this CPU affords (issue 36, RESULTS "The learner"): CQL with
# cql_2x256.yaml's objective (alpha 5, target clipping, 128 rows per task = 64 own + 64 shared)
# on 2x64 networks with 4 sampled actions per row from each of uniform, pi(.|s) and pi(.|s'),
# instead of 2x256 and 10. Its actor maximises Q at the batch's states (with SAC's entropy term)
# and imitates nothing, shared rows included: the shared rows shape only the critic. Kept for the
# comparison only if No Sharing learns at this size (the No Sharing probe comes first).
base: cql_2x256.yaml
actor_hidden: [64, 64]
critic_hidden: [64, 64]
n_sampled_actions: 4
precision: auto
eval_episodes: 50
