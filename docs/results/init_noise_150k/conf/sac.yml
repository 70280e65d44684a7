# docs/results/init_noise_150k: the shipped file with wider random starts in pretraining
# (init_position_noise_m 0.02 -> 0.25 per axis, init_velocity_noise_m_s 0.05 -> 1.0 per
# axis); evaluation and fine-tuning keep the env's default starts.
# SB3 SAC on MultiTaskQuad-v0, pretraining on the source task set (rl-zoo3 format).
# The same budget, networks and update schedule as repmt_sac.yml, for a fair comparison.
MultiTaskQuad-v0:
  n_timesteps: !!float 1.5e5
  policy: 'MultiInputPolicy'
  env_kwargs:
    task_set: source
    init_position_noise_m: 0.25
    init_velocity_noise_m_s: 1.0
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
  policy_kwargs: "dict(net_arch=[128, 128])"
