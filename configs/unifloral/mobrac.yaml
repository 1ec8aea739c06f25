# mobrac: MoBRAC, the paper's second new method: ReBRAC on MOPO's world-model rollouts; actor LayerNorm as the paper's config.
# Every switch of algorithms/unifloral.py is set here; `values` are the swept ranges (those of the standalone
# method's config; docs/unifloral.md). Local: python -m unifloral_kit.sweep configs/unifloral/mobrac.yaml
#   --dataset <id> --runs P --workers W  (trains the world model first if there is none)
# wandb: wandb sweep configs/unifloral/mobrac.yaml  (then wandb agent <sweep id>; set dataset below)
program: algorithms/unifloral.py
method: random
name: mobrac
metric: {name: eval/score, goal: maximize}
parameters:
  dataset: {value: "hopper-medium"}
  num_updates: {value: 1000000}
  eval_interval: {value: 2500}
  eval_final_episodes: {value: 1000}
  lr: {value: 0.001}
  actor_lr: {value: 0.001}
  lr_schedule: {value: "constant"}
  batch_size: {value: 1024}
  gamma: {value: 0.99}
  polyak_step: {value: 0.005}
  normalize_obs: {value: false}
  init: {value: "released"}
  actor_hidden_dims: {value: [256, 256, 256]}
  actor_ln: {value: true}
  deterministic: {value: true}
  deterministic_eval: {value: false}
  tanh_mean: {value: true}
  log_std_param: {value: false}
  log_std_min: {value: -5.0}
  log_std_max: {value: 2.0}
  num_critics: {value: 2}
  critic_hidden_dims: {value: [256, 256, 256]}
  critic_ln: {value: true}
  actor_q_coef: {value: 1.0}
  aggregate_q: {value: "min"}
  normalize_q: {value: true}
  q_target_in_actor: {value: false}
  actor_bc_coef:
    values: [0.0005, 0.001, 0.002, 0.003, 0.03, 0.1, 0.3, 1.0]
  bc_mean_over_actions: {value: false}
  use_awr: {value: false}
  awr_temperature: {value: 1.0}
  awr_exp_adv_clip: {value: 100.0}
  critic_updates_per_step: {value: 2}
  target_actor: {value: true}
  policy_noise: {value: 0.2}
  noise_clip: {value: 0.5}
  critic_bc_coef:
    values: [0.0, 0.0001, 0.0005, 0.001, 0.005, 0.01, 0.1]
  diversity_coef: {value: 0.0}
  value_target: {value: false}
  value_expectile: {value: 0.8}
  value_critic: {value: "target"}
  entropy_loss: {value: false}
  init_entropy_coef: {value: 1.0}
  actor_entropy_coef: {value: 0.0}
  critic_entropy_coef: {value: 0.0}
  model_based: {value: true}
  rollout_interval: {value: 1000}
  rollout_batch_size: {value: 50000}
  model_retain_epochs: {value: 5}
  rollout_buffer: {value: fifo}
  rollout_past_terminal: {value: false}
  rollout_nonfinite: {value: drop}
  rollout_clip: {value: true}
  real_ratio: {value: 0.05}
  rollout_length:
    values: [1, 5]
  penalty_type: {value: max_std}  # MOPO's paper and the released code's u(s, a), for which the eta range was tuned
  penalty_coef:
    values: [0.0, 0.25, 0.5, 1.0, 5.0]
  seed:
    values: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
      30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58,
      59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87,
      88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99]
