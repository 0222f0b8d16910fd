# Meta-World door and drawer in one scene, 4 tasks, on the scripted stand-in for the paper's data (the
# data of results/v3/). The paper's composition on an online learner's replay is
# specs/metaworld_door_drawer.yaml; this file keeps the earlier data reproducible.
#
# One MuJoCo scene composed from Meta-World v3's own assets (Sawyer base, the door of
# sawyer_door_pull.xml, the drawer of sawyer_drawer.xml), so all four tasks share one 39-dim
# observation: obs[4:7] door handle, obs[11:14] drawer handle, goal slot zero (hidden); see
# relabel/sources/generate/door_drawer.py. Each task starts with its own object in its Meta-World
# start state (door-close: door open; drawer-close: drawer open) and the other object closed.
#
# door-open and drawer-close get 152k transitions of `scripted-mix` data (the scripted policy
# with a random-action probability falling from 1 to 0 across 760 episodes), door-close and
# drawer-open 2k expert transitions (10 episodes), as in the paper. Episodes are 200 steps and do
# not end at success. Rewards are binary success from the task's own Meta-World test; every row
# carries the oracle success of all four tasks (for `all`, `cds` and the shared-data statistic).
# The earlier two-scene benchmark is specs/metaworld_two_scenes.yaml.
name: metaworld-door-drawer-scripted
tasks:
  - name: door-open
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: door-open, quality: scripted-mix, transitions: 152000, seed: 0}}
  - name: door-close
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: door-close, quality: expert, transitions: 2000, seed: 0}}
  - name: drawer-open
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: drawer-open, quality: expert, transitions: 2000, seed: 0}}
  - name: drawer-close
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: drawer-close, quality: scripted-mix, transitions: 152000, seed: 0}}
reward: {kind: from_source}
split: {kind: per_source}
sharing:
  - {kind: none}
  - {kind: all}
  - {kind: uds}
  - {kind: cds, percentile: 50}
  - {kind: cuds, percentile: 50}
output: {dir: runs/metaworld_door_drawer_scripted, formats: [parquet, hdf5]}
# Evaluation rolls out in the same scene and start states the data was generated in, named as a
# gymnasium id with the module that registers it.
evaluation:
  kind: metaworld
  envs:
    door-open: "relabel.sources.generate.door_drawer:relabel/DoorDrawer-door-open-v1"
    door-close: "relabel.sources.generate.door_drawer:relabel/DoorDrawer-door-close-v1"
    drawer-open: "relabel.sources.generate.door_drawer:relabel/DoorDrawer-drawer-open-v1"
    drawer-close: "relabel.sources.generate.door_drawer:relabel/DoorDrawer-drawer-close-v1"
  max_episode_steps: 200
  episodes: 50
