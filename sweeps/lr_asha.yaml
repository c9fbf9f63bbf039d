# An example search: learning rates and batch size of the fast recipe, Optuna with ASHA stopping.
name: lr_asha
recipe: fast
config:
  torch_threads: 1
  total_env_steps: 300000
search:
  actor_lr: {loguniform: [1.0e-4, 1.0e-3]}
  critic_lr: {loguniform: [1.0e-4, 1.0e-3]}
  batch_size: {choice: [128, 256, 512]}
searcher: optuna
num_samples: 8
metric: mean_distance_m
mode: min
asha: {grace_period: 100000, reduction_factor: 2}
max_concurrent: 2
