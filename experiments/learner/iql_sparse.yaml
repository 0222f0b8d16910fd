# IQL set up for sparse goal tasks as its paper sets it up for AntMaze (Kostrikov et al. 2022,
# appendix: rewards r - 1, expectile 0.9, inverse temperature 10), on iql_grid.yaml's networks,
# batch, budget and evaluation. Chosen from the IQL paper, not from any result here; the same for
# every policy of a domain.
base: iql_grid.yaml
reward_bias: -1.0
iql_expectile: 0.9
iql_temperature: 10.0
