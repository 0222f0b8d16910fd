# Meta-World door and drawer in one scene, 4 tasks, the CDS/UDS paper's composition on data made the
# paper's way.
#
# One MuJoCo scene composed from Meta-World v3's own assets (Sawyer base, the door of
# sawyer_door_pull.xml, the drawer of sawyer_drawer.xml), so all four tasks share one 39-dim
# observation: obs[4:7] door handle, obs[11:14] drawer handle, goal slot zero (hidden); see
# relabel/sources/generate/door_drawer.py. Each task starts with its own object in its Meta-World
# start state (door-close: door open; drawer-close: drawer open) and the other object closed.
#
# door-open and drawer-close: `quality: replay`, the replay buffer of an online learner, as the
# paper's (and D4RL's) medium-replay data: stable-baselines3 SAC trained from scratch on the task's
# Meta-World v3 shaped reward, every transition it collected, in order, until the stop rule or the
# row budget (152k), whichever comes first. Stop rule, fixed before any offline result: every 5000
# environment steps 10 evaluation episodes of the deterministic policy; stop at the first
# evaluation with >= 50% success (the policy is then "medium"). door-close and drawer-open: 2k
# scripted expert transitions (10 episodes), as in the paper. Episodes are 200 steps and do not
# end at success. Rewards are binary success from the task's own Meta-World test; every row carries
# the oracle success of all four tasks (for `all`, `cds` and the shared-data statistic). The
# scripted stand-in of results/v3/ is specs/metaworld_door_drawer_scripted.yaml.
name: metaworld-door-drawer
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
  - {kind: none}
  - {kind: all}
  - {kind: uds}
  - {kind: cds, percentile: 50}
  - {kind: cuds, percentile: 50}
output: {dir: runs/metaworld_door_drawer, formats: [parquet, hdf5]}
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
