# gymnasium's Pendulum-v1 kept upright: a system none of us wrote, named in one config.
# Safe iff the pendulum is within 120 degrees of upright (examples/pendulum/pendulum.py).
# Run from the repository root: python -m safepred.fit --config conf/examples/pendulum.yaml
seed_everything: 0
collect:
  system: gymnasium
  root: data/pendulum
  system_kwargs:
    env_id: Pendulum-v1
    safe: examples.pendulum.pendulum.upright
    state: examples.pendulum.pendulum.state
    expert: examples.pendulum.pendulum.expert
    state_names: [theta, theta_dot]
  # Pendulum's own time limit is 200 steps (a time-limit end censors)
  episodes: 60
  max_steps: 200
  eval_episodes: 400
  eval_max_steps: 200
  image_size: 64
  num_envs: 2
  distill: {iterations: 2, episodes_per_iteration: 4, max_steps: 200, epochs: 3}
  controllers:
    - {kind: distilled}
    - {kind: distilled, noise: 0.6}
    - {kind: random}
data:
  horizons: [10, 20, 30]
  window: 4
  batch_size: 128
  splits: [0.46, 0.12, 0.3, 0.12]
  stop_fraction: 0.2
model:
  predictor:
    class_path: safepred.models.MonolithicSequence
    init_args: {kind: transformer}
trainer:
  max_epochs: 10
  accelerator: cpu
stage_max_epochs: {encoder: 5}
conformal: {q_candidates: [2]}
