# Donkey for tracks in colours it never saw (docs/results/shift-appearance-invariance.md):
#   python -m safepred.fit --config conf/donkey.yaml --config conf/shift/donkey.yaml
# The simulator draws every training frame again under 2 of 48 palettes, lights and
# textures, and an invariance stage trains the encoder to read each drawing as the
# recorded frame (docs/method.md, "Robust encoders and test-time adaptation"). In the
# loop the encoder's normalisation follows a new palette within about 16 frames
# (momentum 0.6, chosen on the replay's tuning drives, seed 7).
model:
  predictor:
    init_args: {views: 48, views_per_frame: 2}
stage_max_epochs: {encoder: 7, invariance: 6}
monitor: {adapt: always, adapt_momentum: 0.6}
