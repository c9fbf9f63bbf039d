# The seed study of the general recipe: 3 seeds, two at a time (one torch thread each).
name: general_seeds
recipe: general
config:
  torch_threads: 1
search:
  seed: {grid: [1, 2, 3]}
searcher: grid
metric: mean_distance_m
mode: min
max_concurrent: 2
