# sb3-contrib TQC on MultiTaskQuad-v0, pretraining on the source task set (rl-zoo3 format).
# SAC's budget, networks, update schedule, learning rate, batch, gamma and tau (sac.yml); TQC's
# own parameters at sb3-contrib's defaults (2 critics of 25 quantiles, 2 dropped per critic).
# Not in the equal-budget tuning grid that set SAC's, RepMT-SAC's and CTRL-SAC's lr and tau
# (docs/results/tuning_grid_50k/); see docs/baselines.md.
MultiTaskQuad-v0:
  n_timesteps: !!float 1.5e5
  policy: 'MultiInputPolicy'
  env_kwargs:
    task_set: source
  n_envs: 4
  learning_starts: 5000
  buffer_size: 300000
  batch_size: 256
  learning_rate: !!float 7.3e-4
  train_freq: 1
  gradient_steps: 2
  gamma: 0.98
  tau: 0.02
  ent_coef: 'auto'
  top_quantiles_to_drop_per_net: 2
  policy_kwargs: "dict(net_arch=[128, 128], n_critics=2, n_quantiles=25)"
