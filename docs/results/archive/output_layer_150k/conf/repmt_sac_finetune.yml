# PROTOCOL RUN (docs/results/archive/output_layer_150k): the shipped fine-tuning file with the
# recommended trainable_phi_layers: 1 (phi's output layer and its LayerNorm learn by TD);
# everything else is the shipped file.
# Fine-tuning a pretrained repmt_sac model on the OOD task set, read by `sb3-repmt finetune`
# and `sb3-repmt reproduce`. 10% of the pretraining budget, as in the paper; the warm-up
# refills the (empty) buffer. actor_loss, awac_temperature and fit_heads are arguments of
# sb3_repmt.fine_tune (RepMTSAC.fine_tune_defaults, written out here): the actor learns by
# advantage-weighted regression on the replay actions, not by the SAC step (which collapsed the
# OOD policy in every seed); the closed-form head fit made it worse here, so it is off. The
# choice was made on validation OOD tasks: docs/results/indep_phi_150k/README.md.
# awac_advantage: target ranks the replay actions by their TD targets (observed reward, then the
# target critics' value), not by the frozen critic's Q(s, a), which orders the policy's actions
# at chance on the OOD tasks: docs/results/advantage_probe/README.md (chosen there by a rule
# written before the runs, on validation OOD tasks).
# Not the default but recommended: trainable_phi_layers: 1 (phi's output layer keeps learning by
# TD, the rest of phi and mu frozen) ended above the pretrained policy in 9 of 10 runs with 2.5x
# this recipe's mean gain: docs/results/unfrozen_select_150k/README.md.
MultiTaskQuad-v0:
  n_timesteps: 15000
  learning_starts: 2000
  n_envs: 4
  env_kwargs:
    task_set: ood
  actor_loss: awac
  awac_temperature: 0.1
  awac_advantage: target
  fit_heads: false
  trainable_phi_layers: 1
