# dynamics: the world model that mopo, morel and combo load (the paper's hyperparameter table, Dynamics row; docs/settings.md).
# One model per dataset; nothing is swept. Train it: python algorithms/dynamics.py --dataset <id>
# The sweep runner trains one with these settings when a model-based sweep finds none (unifloral_kit.sweep --dynamics_config).
program: algorithms/dynamics.py
method: grid
name: dynamics
parameters:
  dataset: {value: hopper-medium}
  num_members: {value: 7}
  num_elites: {value: 5}
  num_layers: {value: 4}
  activation: {value: relu}  # the released code's (MBPO/MOPO's recipe: swish, --standardise true, --patience 5, --member_order own)
  standardise: {value: false}  # raw inputs and targets, as the released code
  layer_size: {value: 200}
  lr: {value: 0.001}
  weight_decay: {value: 2.5e-05}
  batch_size: {value: 256}
  logvar_bound_coef: {value: 0.01}
  logvar_bounds: {value: shared}  # one pair for the ensemble, as the released code
  holdout_ratio: {value: 0.2}
  holdout_units: {value: raw}  # elites (and early stopping) by the targets' own units, as the released code
  num_epochs: {value: 400}
  patience: {value: 0}  # every epoch, the last one's weights and elites, as the released code
  member_order: {value: shared}  # one minibatch order for every member, as the released code
