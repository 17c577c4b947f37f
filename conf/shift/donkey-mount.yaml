# Donkey for a camera that may be knocked sideways on the car (docs/results/moved-camera-training.md):
#   python -m safepred.fit --config conf/donkey.yaml --config conf/shift/donkey-mount.yaml
# The encoder trains with half of each batch seen through a camera turned sideways by up
# to 10 % of the width and rolled by up to 10 deg as the 4:3 camera rolls
# (model.predictor.init_args.geometric), reconstructed and encoded as the unmoved frame;
# the mount check still undoes a move it finds (monitor.mount: adapt, as in
# conf/donkey.yaml). On 40 fresh drives through a camera turned 6.8 deg, which the check
# can judge only from the 1,600th frame, ECE at k = 30 was .033-.034 instead of
# .055-.058 (two seeds); at k = 60 and 90 .039-.094, depending on the seed. The clean
# cost depends on the seed too: test AUROC +0.010 to +0.016 on one, -0.004 to -0.006 on
# the other. Fit more than one seed. Rolls, pitches and zooms rest on the check either way.
model:
  predictor:
    init_args: {geometric: 0.1}
