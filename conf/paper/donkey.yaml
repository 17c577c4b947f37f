# Paper-like scale for the Donkey track (meant for a GPU).
#   python -m safepred.fit --config conf/donkey.yaml --config conf/paper/donkey.yaml
collect:
  root: data/donkey-paper
  episodes: 600
  max_steps: 1000
  # cal / val / test: 500 / 1000 / 500 evaluation episodes
  eval_episodes: 2000
  eval_max_steps: 300
data:
  batch_size: 128
  num_workers: 4
trainer:
  max_epochs: 100
  accelerator: auto
stage_max_epochs: {encoder: 500}
