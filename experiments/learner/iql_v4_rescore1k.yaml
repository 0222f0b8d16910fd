# The rescoring-period twin of iql_v4.yaml (issue 29): the critic rescores every 1k updates
# instead of every 2.5k, so round 0 (the UDS weights) lasts a tenth of the budget. Run for every
# weighted policy alike (CDS, CUDS); the grid keeps whichever period the evidence favours.
base: iql_v4.yaml
rescore_every: 1000
