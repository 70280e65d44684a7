# Fine-tuning a pretrained repmt_sac model on the OOD task set, read by `sb3-repmt finetune`
# and `sb3-repmt reproduce`. 10% of the pretraining budget, as in the paper; the warm-up
# refills the (empty) buffer. The recipe (sb3_repmt.common.recipes): phi and mu frozen, the
# actor learns by advantage-weighted regression on the replay actions (weights from their TD
# targets), not by the SAC step, which collapsed the OOD policy in every seed; chosen on
# validation OOD tasks: docs/results/indep_phi_150k/ and docs/results/advantage_probe/.
# The alternative `recipe: trained_awac` trains phi and mu too (19 of 20 validation runs
# improved at 150k: docs/results/unfrozen_select_150k/; one collapse in 10 at 250k:
# docs/results/task_only_heads_250k/).
MultiTaskQuad-v0:
  n_timesteps: 15000
  learning_starts: 2000
  n_envs: 4
  env_kwargs:
    task_set: ood
  recipe: frozen_awac
