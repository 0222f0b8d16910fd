# The exposure control of the paper's-data comparison (issue 29): the sharing policies see 64 own rows
# per task in each batch (half of batch_per_task 128, the other half shared); No Sharing sees 128.
# No Sharing under this config sees 64 own rows per task, so a table can tell "fewer own rows per
# update" from "the shared rows". Everything else is iql_grid.yaml's.
base: iql_grid.yaml
batch_per_task: 64
