# The exposure control of the paper's comparison (issue 29): iql_v4.yaml with 64 rows per task per
# batch. The sharing policies see 64 own rows (half of 128, the other half shared); No Sharing
# under this config sees 64 own rows too, so the table can tell "fewer own rows per update" from
# "the shared rows".
base: iql_v4.yaml
batch_per_task: 64
