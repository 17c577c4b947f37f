# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config conf/variants/bilstm.yaml
model:
  class_path: safepred.tasks.MonolithicSequenceTask
  init_args:
    kind: bilstm
