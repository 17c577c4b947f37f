# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config conf/variants/cnn.yaml
model:
  class_path: safepred.tasks.MonolithicCNNTask
