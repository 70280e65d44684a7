# sb3-contrib CrossQ on MultiTaskQuad-v0, pretraining on the source task set (rl-zoo3 format).
# CrossQ 2.9 has only MlpPolicy: the Dict observation is flattened by gymnasium's
# FlattenObservation (the same wrapper the sb3-repmt commands use for crossq models).
# SAC's budget, update schedule, batch and gamma (sac.yml); CrossQ's own choices at
# sb3-contrib's defaults (no target network, batch renormalisation, policy delay 3, Adam
# betas (0.5, 0.999), learning rate 1e-3). Its critic is 256 wide instead of the library's 1024
# (the paper's 2048) to fit the 2-core CPU: see docs/baselines.md, for what that costs.
MultiTaskQuad-v0:
  n_timesteps: !!float 1.5e5
  policy: 'MlpPolicy'
  env_wrapper: gymnasium.wrappers.FlattenObservation
  env_kwargs:
    task_set: source
  n_envs: 4
  learning_starts: 5000
  buffer_size: 300000
  batch_size: 256
  learning_rate: !!float 1e-3
  train_freq: 1
  gradient_steps: 2
  gamma: 0.98
  ent_coef: 'auto'
  policy_delay: 3
  policy_kwargs: "dict(net_arch=dict(pi=[128, 128], qf=[256, 256]))"
