# Paper scale for CartPole (meant for a GPU): 300 training episodes, 2000 evaluation
# episodes for calibration, validation and test (500 / 1000 / 500).
#   python -m safepred.fit --config conf/cartpole.yaml --config conf/paper/cartpole.yaml
collect:
  root: data/cartpole-paper
  episodes: 300
  max_steps: 300
  eval_episodes: 2000
  eval_max_steps: 300
data:
  batch_size: 64
  num_workers: 4
trainer:
  max_epochs: 100
  accelerator: auto
stage_max_epochs: {encoder: 500}
