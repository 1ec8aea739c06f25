# combo: fixed settings and swept ranges (the paper's table of prior methods' hyperparameters; docs/settings.md).
# Local: python -m unifloral_kit.sweep configs/algorithms/combo.yaml --dataset <id> --runs P --workers W
#   (uses the newest world model for the dataset in <results_dir>/dynamics/, training one first if there is none)
# wandb: wandb sweep configs/algorithms/combo.yaml  (train the world model first; set dataset below)
program: algorithms/combo.py
method: random
name: combo
metric: {name: eval/score, goal: maximize}
parameters:
  dataset: {value: hopper-medium}
  num_updates: {value: 3000000}
  eval_interval: {value: 2500}
  eval_final_episodes: {value: 1000}
  gamma: {value: 0.99}
  polyak_step: {value: 0.005}
  batch_size: {value: 256}
  normalize_obs: {value: false}
  num_critics: {value: 10}
  cql_temperature: {value: 1.0}
  rollout_interval: {value: 1000}
  rollout_batch_size: {value: 50000}
  model_retain_epochs: {value: 5}
  lr:
    values: [0.0001, 0.0003]
  actor_lr:
    values: [1.0e-05, 3.0e-05, 0.0001]
  rollout_length:
    values: [1, 5, 25]
  real_ratio:
    values: [0.5, 0.8]
  cql_min_q_weight:
    values: [0.5, 1.0, 5.0]
  seed:
    values: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
      30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58,
      59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87,
      88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99]
