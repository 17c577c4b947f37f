# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config safepred/variants/composite_bilstm.yaml
model:
  predictor:
    class_path: safepred.models.CompositeLatentPredictor
    init_args: {forecaster: bilstm}
