# Donkey for tracks in colours it never saw, from drives under new palettes (docs/results/shift-appearance-invariance.md,
# "Drives under new palettes, in the own look"):
#   python -m safepred.fit --config conf/donkey.yaml --config conf/shift/donkey-own.yaml
# 60 of 160 training episodes (a seeded draw) are driven under a new palette and recorded
# as the camera would have seen them in the system's own look, so the monitor learns how
# the controller drives under new palettes (collect.randomized_look). The simulator draws
# every training frame again under 2 of 48 palettes, lights and textures, and an
# invariance stage trains the encoder to read each drawing as the recorded frame
# (docs/method.md, "Robust encoders and test-time adaptation"). In the loop the encoder's
# normalisation follows a new palette within about 16 frames (momentum 0.6, chosen on the
# replay's tuning drives, seed 7). Its own root: the randomized share is drawn from the
# episode count, so it never shares one with the default's 100 episodes.
collect:
  root: data/donkey-own
  episodes: 160
  randomized: 0.375
  randomized_look: own
model:
  predictor:
    init_args: {views: 48, views_per_frame: 2}
stage_max_epochs: {encoder: 7, invariance: 4}
monitor: {adapt: always, adapt_momentum: 0.6}
