# Paper scale for CarRacing (meant for a GPU): ~240K training samples (240 episodes x 1000
# steps, a fifth of them for early stopping) and 600 evaluation episodes of 500 steps for
# calibration, validation and test (150 / 300 / 150), 500 epochs for the VAE and 100 for
# the other stages. Use on top of conf/racing.yaml:
#   python -m safepred.fit --config conf/racing.yaml --config conf/paper/racing.yaml
collect:
  root: data/racing-paper
  episodes: 240
  max_steps: 1000
  eval_episodes: 600
  eval_max_steps: 500
data:
  batch_size: 128
  num_workers: 4
trainer:
  max_epochs: 100
  accelerator: auto
stage_max_epochs: {encoder: 500}
