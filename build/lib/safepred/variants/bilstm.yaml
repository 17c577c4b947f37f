# Predictor variant: combine with a system config, e.g.
#   python -m safepred.fit --config conf/donkey.yaml --config safepred/variants/bilstm.yaml
model:
  predictor:
    class_path: safepred.models.MonolithicSequence
    init_args: {kind: bilstm}
