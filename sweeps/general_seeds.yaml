# The seed study of the general recipe (the default policy's): 8 seeds, two at a time (one torch
# thread each).
name: general_seeds
recipe: general
config:
  torch_threads: 1
search:
  seed: {grid: [1, 2, 3, 4, 5, 6, 7, 8]}
searcher: grid
metric: mean_distance_m
mode: min
max_concurrent: 2
