# TEST DATA: specs/antmaze_medium.yaml's tasks, reward, split and evaluation on locally generated
# AntMaze-shaped data (`relabel generate antmaze-shaped`: D4RL/antmaze's keys and shapes, the ant
# under correlated random actions in the real gymnasium-robotics AntMaze_Medium-v4, so it rarely
# reaches a goal). It runs the AntMaze path offline, end to end (build, train, evaluate in the
# real env); it is not a substitute for D4RL, and its name says so in every output.
name: antmaze-medium-3goals-shaped-test-data
source: {kind: generate, generator: antmaze-shaped, params: {maze: medium, transitions: 50000, seed: 0}}
observation: [observation, achieved_goal]
tasks:
  - {name: far-corner, goal: [10.0, -10.0]}
  - {name: top-right, goal: [10.0, 10.0]}
  - {name: bottom-left, goal: [-10.0, -10.0]}
reward: {kind: goal_reached, radius: 0.5, terminate_on_success: true, position: achieved_goal}
split: {kind: random_chunks, n_chunks: 50, seed: 0}
sharing:
  - {kind: none}
  - {kind: uds}
  - {kind: cuds, percentile: 50, weight_own_prob: 0.5}
output: {dir: runs/antmaze_medium_shaped, formats: [parquet, hdf5]}
evaluation: {kind: maze, env_id: AntMaze_Medium-v4, max_episode_steps: 1000, episodes: 50, seed: 0}
