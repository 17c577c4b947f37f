# Donkey for a camera that may be knocked sideways on the car (docs/results/moved-camera-training.md):
#   python -m safepred.fit --config conf/donkey.yaml --config conf/shift/donkey-mount.yaml
# The encoder trains with half of each batch seen through a camera turned sideways by up
# to 10 % of the width and rolled by up to 10 deg (model.predictor.init_args.geometric),
# reconstructed and encoded as the unmoved frame; the mount check still undoes a move it
# finds (monitor.mount: adapt, as in conf/donkey.yaml). On 40 fresh drives through a
# camera turned 6.8 deg, which the check can judge only from the 1,600th frame, ECE was
# .037-.057 instead of .055-.078 (two seeds); it costs 0.003-0.007 of clean test AUROC,
# beyond the seeds' spread. Rolls, pitches and zooms rest on the check either way.
model:
  predictor:
    init_args: {geometric: 0.1}
