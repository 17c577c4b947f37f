# Paper scale for CarRacing (meant for a GPU): ~240K training samples and 60K for each of
# calibration, validation and test (400 episodes x 1000 steps, split 0.55/0.15/0.15/0.15),
# 500 epochs for the VAE and 100 for the other stages. Use on top of conf/racing.yaml:
#   python -m safepred.fit --config conf/racing.yaml --config conf/paper/racing.yaml
collect:
  root: data/racing-paper
  episodes: 400
  max_steps: 1000
data:
  batch_size: 128
  num_workers: 4
trainer:
  max_epochs: 100
  accelerator: auto
stage_max_epochs: {encoder: 500}
