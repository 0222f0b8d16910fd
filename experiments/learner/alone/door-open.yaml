# door-open alone: the door-open task of specs/metaworld_door_drawer_scripted.yaml (the same 152k scripted-mix rows, the same
# scene and evaluation) as a one-task spec, for the like-for-like check against d3rlpy's IQL, which
# benchmarks/peers/peer_d3rlpy.py trains on this task's rows of the four-task export.
name: metaworld-door-open-alone
tasks:
  - name: door-open
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: door-open, quality: scripted-mix, transitions: 152000, seed: 0}}
reward: {kind: from_source}
split: {kind: per_source}
sharing:
  - {kind: none}
output: {dir: runs/alone/door-open, formats: [parquet]}
evaluation:
  kind: metaworld
  envs:
    door-open: "relabel.sources.generate.door_drawer:relabel/DoorDrawer-door-open-v1"
  max_episode_steps: 200
  episodes: 50
