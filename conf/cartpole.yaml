# CartPole from pixels. Safe iff |theta| <= 6 degrees; episodes run on to 48 degrees.
seed_everything: 0
collect:
  system: cartpole
  root: data/cartpole
  # training episodes (train / stop); cal / val / test get many more evaluation episodes
  # (calibration and bounds rest on the number of independent episodes), as long as the
  # training episodes and the drives served: calibrators fitted on the first 150 steps
  # doubled calibrated ECE on 300-step episodes (docs/results/coverage-audits-full-length.md)
  episodes: 100
  max_steps: 300
  eval_episodes: 400
  eval_max_steps: 300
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
  # with evaluation episodes: train / stop from the training episodes, cal / val / test
  # 1:2:1 from the evaluation episodes (100 / 200 / 100)
  splits: [0.4, 0.15, 0.3, 0.15]
  stop_fraction: 0.2
# A single frame shows no velocity, and a 64x64 frame shows a 6 degree pole as a shift of
# a pixel or two, which reconstruction barely weighs: a linear probe reads the pole angle
# from the former default's VQ-VAE codes with R^2 0.34 (from the frames themselves: 0.85).
# The default is a Transformer over VAE latents whose encoder is also trained to carry the
# simulator's true state (state_weight: privileged information at training time only; at
# run time it reads frames alone). Over 3 seeds it has the lowest mean cal FPR, 0.246,
# against 0.249 without state supervision (within the seeds' spread) and 0.259 for the
# former VQ-VAE + Transformer (seed 0), and on test it reaches the state oracle's AUROC
# (docs/results/state-oracle.md). Variants stacked on this config inherit
# state_weight; --model.predictor.init_args.state_weight=0 turns it off.
model:
  predictor:
    class_path: safepred.models.MonolithicSequence
    init_args: {kind: transformer, state_weight: 10.0}
trainer:
  max_epochs: 10
  accelerator: cpu
stage_max_epochs: {encoder: 6}
# In the robot's loop (step) the encoder's batch-norm statistics stay the fitted ones:
# with this default, following the stream of frames (adapt: always, or shifted) costs
# alarm F1 0.03-0.19 on clean episodes and raises the served chance's ECE from 0.02-0.03
# to 0.06-0.19 (docs/results/shift-in-the-loop.md). --monitor.adapt=always turns
# it on.
monitor: {adapt: "off"}
# The valid bounds' bins: a count chosen on cal for each window's bound plus the spread of
# the chances its bin pools, each bin at most 0.25 wide in P(safe). Chosen by the bound
# alone, two or three bins spanned up to 0.74 of P(safe) and missed 4 of 30 bands of it in
# 15-23 % of 40 draws; these hold all 30 within noise at a mean bound of 0.050-0.075
# (docs/results/local-coverage.md).
conformal: {q_objective: bound_and_spread, max_span: 0.25}
