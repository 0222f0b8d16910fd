# The paper's Table 9 "expert 2k" row on the one-scene Meta-World ("medium 2k":
# specs/metaworld_door_open_medium2k.yaml; the full replay: specs/metaworld_door_drawer.yaml): door-open has only 2k expert transitions of
# its own (10 episodes, like door-close and drawer-open), so what it learns beyond imitation must come
# from the other tasks' data: door-close 2k expert, drawer-open 2k expert, drawer-close the learner's replay
# (as in specs/metaworld_door_drawer.yaml). The policies of that table: none, uds, cuds. The table's
# number is door-open's success; the other tasks are evaluated too.
name: metaworld-door-open-limited
tasks:
  - name: door-open
    source: {kind: generate, generator: metaworld-door-drawer,
             params: {task: door-open, quality: expert, transitions: 2000, seed: 0}}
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
  - {kind: none}
  - {kind: uds}
  - {kind: cuds, percentile: 50}
output: {dir: runs/metaworld_door_open_limited, formats: [parquet, hdf5]}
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
