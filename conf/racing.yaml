# CarRacing-v3 from pixels. Safe iff the car's centre is on a road tile.
# gymnasium draws each frame with pygame (~100 steps/s here), so collection is the slow part.
seed_everything: 0
collect:
  system: carracing
  root: data/racing
  # training episodes (train / stop); cal / val / test get many more, shorter evaluation
  # episodes (calibration and bounds rest on the number of independent episodes; CarRacing
  # renders at ~150 frames/s here, so collection sets how many)
  episodes: 80
  max_steps: 400
  eval_episodes: 200
  eval_max_steps: 300
  image_size: 64
  num_envs: 2
  seed: 0
  distill: {iterations: 3, episodes_per_iteration: 3, max_steps: 500, epochs: 5, policy_size: 32}
  # CarRacing forgives steering errors; speeding (a gas bias) is what takes it off the road.
  controllers:
    - {kind: distilled, weight: 1}
    - {kind: distilled, weight: 1, noise: 1.0}
    - {kind: distilled, weight: 1, action_bias: [0.0, 0.5, 0.0]}
    - {kind: distilled, weight: 1, noise: 0.8, action_bias: [0.0, 0.4, 0.0]}
data:
  horizons: [60, 120, 180]
  window: 4
  batch_size: 128
  # with evaluation episodes: train / stop from the training episodes, cal / val / test
  # 1:2:1 from the evaluation episodes (50 / 100 / 50)
  splits: [0.4, 0.15, 0.3, 0.15]
  stop_fraction: 0.2
# The CarRacing sweep's choice on cal (README, "Choosing the default predictor: sweeps"):
# a bidirectional LSTM over the VAE latents of the window. The LSTM and the Transformer
# over the same latents are within noise of it (cal FPR 0.182 / 0.182 / 0.188).
model:
  predictor:
    class_path: safepred.models.MonolithicSequence
    init_args: {kind: bilstm}
trainer:
  max_epochs: 10
  accelerator: cpu
stage_max_epochs: {encoder: 6}
