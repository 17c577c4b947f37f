# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config conf/variants/composite_bilstm.yaml
model:
  class_path: safepred.tasks.CompositeLatentTask
  init_args:
    forecaster: bilstm
