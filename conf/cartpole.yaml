# CartPole from pixels. Safe iff |theta| <= 6 degrees; episodes run on to 48 degrees.
seed_everything: 0
collect:
  system: cartpole
  root: data/cartpole
  # calibrators and conformal bounds rest on whole episodes: cal, val and test 30 each
  episodes: 150
  max_steps: 300
  image_size: 64
  num_envs: 2
  seed: 0
  # CartPole needs motion: the CNN policy sees the last 2 frames at full 64x64.
  distill: {iterations: 6, episodes_per_iteration: 20, max_steps: 300, epochs: 8, frames: 2,
            policy_size: 64}
  controllers:
    - {kind: distilled, weight: 1}
    - {kind: distilled, weight: 1, epsilon: 0.15}
    - {kind: distilled, weight: 1, epsilon: 0.3}
data:
  horizons: [10, 20, 30]
  window: 4
  batch_size: 64
  splits: [0.4, 0.2, 0.2, 0.2]
# A single frame shows no velocity: the default is a sequence model over VAE latents.
model:
  class_path: safepred.tasks.MonolithicSequenceTask
  init_args: {kind: lstm}
trainer:
  max_epochs: 10
  accelerator: cpu
