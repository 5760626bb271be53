# Closed-loop success-rate validation on ManiSkill (unseen seeds): success_once / success_at_end per task and
# a rollout video to W&B. Compose with a stage-2 config, e.g.
#   motvla fit --config stages/ae_dp.yaml --config callbacks/rollout.yaml
trainer:
  callbacks+:
    - class_path: motvla.train.callbacks.rollout.RolloutEvaluation
      init_args:
        num_episodes: 10
        every_n_validations: 1
        video_episodes: 1
