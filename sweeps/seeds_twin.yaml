# The seed study of the shipped recipe on the training twin (issue #24): `fast` on 8 seeds, the
# episodes and the periodic evaluations on ArDroneGoToTargetTwin-v0, each trial's best actor judged
# on JSBSim at its end (jsbsim_eval.json in the trial's folder).
name: seeds_twin
recipe: fast
config:
  torch_threads: 1
  simulator: twin
search:
  seed: {grid: [1, 2, 3, 4, 5, 6, 7, 8]}
searcher: grid
metric: mean_distance_m
mode: min
max_concurrent: 2
