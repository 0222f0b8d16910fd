# The learner and budget of the paper's comparison on the paper-way Meta-World data (issue 29,
# results/v4/): iql_sparse_qmax.yaml (the learner the rule of RESULTS "The learner" named) at a
# 10k-update budget, evaluated every 2.5k, the CDS/CUDS critic rescoring every 2.5k (round 0, the
# UDS weights, lasts a quarter of the budget, as in the 20k grids). Budget chosen from the
# No Sharing / Sharing All probe only (results/v4/metaworld-door-drawer-probe-iql-sparse-qmax/):
# both averages peak at the probe's first evaluation (5k: 47.0 and 50.0) and never rise after it
# (10k: 44.2 and 49.8; 20k: 44.8 and 38.5), so twice that point, with the score (the last 3
# evaluations: 5k, 7.5k, 10k) past the plateau. The same for every policy.
base: iql_sparse_qmax.yaml
steps: 10000
eval_every: 2500
checkpoint_every: 2500
rescore_every: 2500
