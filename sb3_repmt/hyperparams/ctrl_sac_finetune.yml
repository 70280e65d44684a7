# Fine-tuning a pretrained ctrl_sac model on the OOD task set, read by `sb3-repmt finetune`.
# 10% of the pretraining budget, as in the paper; the warm-up refills the (empty) buffer.
MultiTaskQuad-v0:
  n_timesteps: 15000
  learning_starts: 2000
  n_envs: 4
  env_kwargs:
    task_set: ood
  recipe: frozen_sac
