# Fine-tuning a pretrained repmt_sac model on the OOD task set, read by `sb3-repmt finetune`
# and `sb3-repmt reproduce`. 10% of the pretraining budget, as in the paper; the warm-up
# refills the (empty) buffer. actor_loss, awac_temperature and fit_heads are arguments of
# sb3_repmt.fine_tune (RepMTSAC.fine_tune_defaults, written out here): the actor learns by
# advantage-weighted regression on the replay actions, not by the SAC step (which collapsed the
# OOD policy in every seed); the closed-form head fit made it worse here, so it is off. The
# choice was made on validation OOD tasks: docs/results/indep_phi_150k/README.md.
MultiTaskQuad-v0:
  n_timesteps: 15000
  learning_starts: 2000
  n_envs: 4
  env_kwargs:
    task_set: ood
  actor_loss: awac
  awac_temperature: 0.1
  fit_heads: false
