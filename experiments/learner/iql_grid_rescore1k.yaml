# The CUDS/CDS rescoring period probe (issue 29): iql_grid.yaml rescores every 5k of 20k updates, so
# round 0 (the UDS weights) lasts a quarter of the budget; this twin rescores every 1k. Run for every
# weighted policy alike; the grid keeps whichever period the evidence favours.
base: iql_grid.yaml
rescore_every: 1000
