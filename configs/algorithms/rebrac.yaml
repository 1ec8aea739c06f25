# rebrac: fixed settings and swept ranges (the paper's table of prior methods' hyperparameters; docs/settings.md).
# Local: python -m unifloral_kit.sweep configs/algorithms/rebrac.yaml --dataset <id> --runs P --workers W
# wandb: wandb sweep configs/algorithms/rebrac.yaml  (then wandb agent <sweep id>; set dataset below)
program: algorithms/rebrac.py
method: random
name: rebrac
metric: {name: eval/score, goal: maximize}
parameters:
  dataset: {value: hopper-medium}
  num_updates: {value: 1000000}
  eval_interval: {value: 2500}
  eval_final_episodes: {value: 1000}
  gamma: {value: 0.99}
  polyak_step: {value: 0.005}
  lr: {value: 0.001}
  batch_size: {value: 1024}
  normalize_obs: {value: false}
  normalize_q: {value: true}
  policy_noise: {value: 0.2}
  noise_clip: {value: 0.5}
  critic_updates_per_step: {value: 2}
  actor_bc_coef:
    values: [0.0005, 0.001, 0.002, 0.003, 0.03, 0.1, 0.3, 1.0]
  critic_bc_coef:
    values: [0.0, 0.0001, 0.0005, 0.001, 0.005, 0.01, 0.1]
  seed:
    values: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
      30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58,
      59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87,
      88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99]
