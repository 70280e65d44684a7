# RepMT-SAC on MultiTaskQuad-v0, pretraining on the source task set (rl-zoo3 format).
# Sized for a 2-core CPU: 128-wide networks, 4 envs, one gradient step per 2 env steps;
# gamma is rl-zoo3's tuned SAC value for the PyBullet envs. learning_rate 3e-4 and tau 0.005
# are RepMT-SAC's best of the equal-budget grid on the source tasks (SAC's best stayed at
# rl-zoo3's 7.3e-4 / 0.02): docs/results/tuning_grid_50k/README.md.
MultiTaskQuad-v0:
  n_timesteps: !!float 1.5e5
  policy: 'RepMTPolicy'
  env_kwargs:
    task_set: source
  n_envs: 4
  learning_starts: 5000
  buffer_size: 300000
  batch_size: 256
  learning_rate: !!float 3e-4
  train_freq: 1
  gradient_steps: 2
  gamma: 0.98
  tau: 0.005
  ent_coef: 'auto'
  feature_coef: 1.0
  feature_steps: 1
  contrastive_members: one
  policy_kwargs: "dict(net_arch=[128, 128], feature_dim=128, phi_hidden_layer_norm=True)"  # ablation: LayerNorm in phi's hidden layers
