# CI's smoke sweep: two trials of a few thousand env steps on a local Ray (one torch thread each).
name: smoke
recipe: fast
config:
  total_env_steps: 3200
  learning_starts: 800
  num_envs: 8
  batch_size: 64
  critic_hidden: [32, 32]
  actor_hidden: [16, 16]
  eval_every_env_steps: 1600
  checkpoint_every_env_steps: 1600
  buffer_size: 5000
  compile: false
  torch_threads: 1
search:
  seed: {grid: [1, 2]}
searcher: grid
metric: mean_distance_m
mode: min
max_concurrent: 2
