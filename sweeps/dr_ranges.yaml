# A grid over domain-randomisation ranges for the general recipe: how much wind and how much
# action delay to train with (training.perturbations.DomainRandomization fields, each range
# set over the 'general' preset's).  Best by the general validation set, which flies the 216
# starts nominal and under model errors, delay included.
name: dr_ranges
recipe: general
config:
  torch_threads: 1
search:
  domain_randomization_ranges:
    grid:
      - {}
      - {wind_force_n: [0.0, 0.5]}
      - {action_delay_steps: [0, 2]}
      - {wind_force_n: [0.0, 0.5], action_delay_steps: [0, 2]}
searcher: grid
metric: perturbed_mean_distance_m
mode: min
max_concurrent: 2
