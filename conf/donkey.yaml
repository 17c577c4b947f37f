# Donkey car on the built-in two-lane track (the default run; laptop-CPU sized).
# Safe iff the car's centre is in the right lane (|pos/cte| <= lane_width / 2).
# To train on real recordings instead, list Tub v2 folders under collect.tubs and say
# where the label comes from under collect.label (see the README).
seed_everything: 0
collect:
  system: donkey
  root: data/donkey
  # training episodes (train / stop); calibrators and conformal bounds rest on whole
  # episodes (windows of one episode are correlated), so cal / val / test get many more,
  # evaluation episodes: they cost simulation and inference, not training. 900
  # (201 / 499 / 200): over 40 draws from 1,000 fresh drives, 500 val episodes bring the
  # bounds' spread over draws from 0.15 / 0.18 / 0.15 of their mean (400) to 0.11 / 0.13
  # / 0.14, and still miss no bin more often than alpha allows (docs/results/coverage-audits-full-length.md,
  # "Five hundred val episodes"). They are as long as the training episodes and the
  # drives the monitor runs on: calibrators fitted on their first 150 steps made k = 90
  # worse than raw on 300-step drives ("Evaluation-episode length")
  episodes: 100
  max_steps: 300
  eval_episodes: 900
  eval_max_steps: 300
  image_size: 64
  num_envs: 2
  seed: 0
  system_kwargs: {lane_width: 0.7}
  distill: {iterations: 3, episodes_per_iteration: 4, max_steps: 400, epochs: 4, policy_size: 32}
  # a steering bias keeps the car drifting into the left lane (unsafe, not crashed);
  # noise makes it leave the road
  controllers:
    - {kind: distilled, weight: 1}
    - {kind: distilled, weight: 1, steer_bias: 0.28}
    - {kind: distilled, weight: 1, steer_bias: 0.25}
    - {kind: distilled, weight: 1, noise: 0.15}
data:
  horizons: [30, 60, 90]
  window: 4
  batch_size: 128
  # train / cal / val / test; with evaluation episodes train takes the training episodes
  # (a fifth of them held out for early stopping) and the eval episodes go 2:5:2 to
  # cal / val / test: 201 / 499 / 200 (whole episodes)
  splits: [0.46, 0.12, 0.3, 0.12]
  stop_fraction: 0.2
# The variant the sweep chose on the cal split (README, "Choosing the default predictor":
# `python -m safepred.sweep --config conf/donkey.yaml --variants all`): a Transformer over
# the VAE latents of the window.
model:
  predictor:
    class_path: safepred.models.MonolithicSequence
    init_args: {kind: transformer}
trainer:
  max_epochs: 15
  accelerator: cpu
# the VAE is the costly stage on a CPU (a VAE step per frame); 7 epochs keep `make run`
# within 15 minutes, set-up included
stage_max_epochs: {encoder: 7}
# The valid bounds' bins: a count chosen on cal for each window's bound plus the spread of
# the chances its bin pools, each bin at most 0.25 wide in P(safe). Two bins (the tightest
# mean bound) spanned up to 0.9 of P(safe), and the true rate of the windows at 0.1-0.9
# fell outside their interval in 12-70 % of 40 draws; these bins hold every band but one
# within noise at a mean bound of 0.06-0.07 (docs/results/local-coverage.md). The paper's
# method keeps its 10 bins.
conformal: {q_candidates: [2, 3, 5, 8, 10], q_objective: bound_and_spread, max_span: 0.25}
# In the robot's loop (step), the encoder's batch-norm statistics follow the stream of
# frames: on fresh drives this undoes darker, lower-contrast or colour-cast cameras and
# costs nothing on clean frames (docs/results/shift-in-the-loop.md). Test metrics
# are unaffected: predict and testing never adapt.
# The alarm is set per drive: at most 5 % of good drives see one (split conformal over
# cal's incident-free drives), read at k = 30. Over 40 cal draws from 500 fresh drives it
# stopped 4.5 % of good drives instead of 62 %, still warned of every incident (17.5 steps
# ahead at the median instead of 23) and rang for nothing 2.8 instead of 14.9 times per
# 1,000 steps (docs/results/episode-alarm.md). All horizons' chances are still served.
# A camera that moved since training is undone before the encoder (mount: adapt): on 40
# fresh drives through a camera the simulator draws rolled 5-12 deg or pitched 5-12 %,
# reads at ECE .012-.043 against clean's .026-.031, where detecting alone would stop
# every drive; clean drives are left as they are (docs/results/moved-camera.md).
monitor: {adapt: always, interrupted_runs: 0.05, alarm_horizons: [30], mount: adapt}
