# SB3 SAC on MultiTaskQuad-v0, pretraining on the source task set (rl-zoo3 format).
# The same budget, networks and update schedule as repmt_sac.yml, for a fair comparison.
MultiTaskQuad-v0:
  n_timesteps: !!float 1.5e5
  policy: 'MultiInputPolicy'
  env_kwargs:
    task_set: source
  n_envs: 4
  learning_starts: 5000
  buffer_size: 300000
  batch_size: 256
  learning_rate: !!float 3e-4
  train_freq: 1
  gradient_steps: 1
  gamma: 0.99
  tau: 0.005
  ent_coef: 'auto'
  policy_kwargs: "dict(net_arch=[128, 128])"
