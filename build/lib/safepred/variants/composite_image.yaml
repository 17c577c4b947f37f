# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config safepred/variants/composite_image.yaml
model:
  predictor:
    class_path: safepred.models.CompositeImagePredictor
    init_args: {forecaster: lstm}
