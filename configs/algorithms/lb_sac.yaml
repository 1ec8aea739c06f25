# lb_sac: LB-SAC (Nikulin et al., 2022, "Q-Ensemble for Offline RL: Don't Scale the Ensemble, Scale the Batch Size"):
# SAC-N with a batch of 10,000 and learning rates 0.0018 (actor, critics and entropy coefficient), 10 critics without
# LayerNorm, 300k updates (CORL's lb_sac.py: 300 epochs of 1,000 updates). Those are fixed on every dataset, as in CORL
# and the paper's reimplementation, so only the seed is sampled. Runs on algorithms/sac_n.py.
# Local: python -m unifloral_kit.sweep configs/algorithms/lb_sac.yaml --dataset <id> --runs P --workers W
# wandb: wandb sweep configs/algorithms/lb_sac.yaml  (then wandb agent <sweep id>; set dataset below)
program: algorithms/sac_n.py
method: random
name: lb_sac
metric: {name: eval/score, goal: maximize}
parameters:
  dataset: {value: hopper-medium}
  num_updates: {value: 300000}
  eval_interval: {value: 2500}
  eval_final_episodes: {value: 1000}
  gamma: {value: 0.99}
  polyak_step: {value: 0.005}
  lr: {value: 0.0018}
  batch_size: {value: 10000}
  normalize_obs: {value: false}
  hidden_dims: {value: [256, 256, 256]}
  init_entropy_coef: {value: 1.0}
  num_critics: {value: 10}
  seed:
    values: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
      30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58,
      59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87,
      88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99]
