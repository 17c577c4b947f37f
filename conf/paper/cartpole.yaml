# Paper scale for CartPole (meant for a GPU): ~90K samples per split.
#   python -m safepred.fit --config conf/cartpole.yaml --config conf/paper/cartpole.yaml
collect:
  root: data/cartpole-paper
  episodes: 1200
  max_steps: 300
data:
  batch_size: 64
  num_workers: 4
trainer:
  max_epochs: 100
  accelerator: auto
stage_max_epochs: {encoder: 500}
