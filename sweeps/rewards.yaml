# A search over the training reward's weights (training.env.RewardWeights) of the fast recipe:
# the distance and body-rate weights and the precision bonus, Optuna with ASHA stopping.
# The paper's authors tuned their reward by hand over twenty-odd variants; this is that search
# as one command.  Evaluation (what "best" means) is always the paper's 216 starts.
name: rewards
recipe: fast
config:
  torch_threads: 1
search:
  reward_distance: {uniform: [0.5, 2.0]}
  reward_rates: {loguniform: [0.25, 4.0]}
  reward_precision_bonus: {uniform: [0.0, 1.0]}
  reward_precision_scale_m: {choice: [0.05, 0.1, 0.2]}
searcher: optuna
num_samples: 12
metric: mean_distance_m
mode: min
asha: {grace_period: 150000, reduction_factor: 2}
max_concurrent: 2
