# RCE in the paper's comparison on the paper-way data (issue 29): rce_grid.yaml (RCE, no CQL term,
# the IQL grid's networks and batch) at iql_v4.yaml's budget and evaluation (10k updates, evaluated
# every 2.5k), so RCE's row of Table 1 is scored like the others.
base: rce_grid.yaml
steps: 10000
eval_every: 2500
checkpoint_every: 2500
