# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config conf/variants/composite_image.yaml
model:
  class_path: safepred.tasks.CompositeImageTask
  init_args:
    forecaster: lstm
