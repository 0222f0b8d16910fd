# The reward-learning baselines of the paper's Table 1 on the one-scene Meta-World door/drawer data
# (the same sources, tasks, rewards and evaluation as specs/metaworld_door_drawer.yaml, so the two
# builds hold the same rows): Reward Predictor, VICE and RCE. Kept as its own spec so that the main
# spec's build, and the rounds its CDS/CUDS runs have written, stay valid while these are added.
name: metaworld-door-drawer-learned
tasks:
  - name: door-open
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: door-open, quality: replay, transitions: 152000, seed: 0,
                     stop_success: 0.5, eval_every: 5000, eval_episodes: 10}}
  - name: door-close
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: door-close, quality: expert, transitions: 2000, seed: 0}}
  - name: drawer-open
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: drawer-open, quality: expert, transitions: 2000, seed: 0}}
  - name: drawer-close
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: drawer-close, quality: replay, transitions: 152000, seed: 0,
                     stop_success: 0.5, eval_every: 5000, eval_episodes: 10}}
reward: {kind: from_source}
split: {kind: per_source}
sharing:
  - {kind: reward_predictor, features: next_obs}
  - {kind: vice}
  - {kind: rce}
output: {dir: runs/metaworld_door_drawer_learned, formats: [parquet, hdf5]}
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
