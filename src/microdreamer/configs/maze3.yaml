# A 3x3 maze (between the default run's 2x2 and Maze-v0's default 4x4) with the default run's
# agent settings (rec scale, lr and ac_lr: default.yaml says why) and its ratio 128.
# About 30-40 min on 2 cores.
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 3}
  max_steps: 120
preset: tiny
agent:
  encoder_keys: [agent_xy, target_xy]
  decoder_keys: [agent_xy, target_xy]
  # measured with the reference's symlog vector loss at scale 100 (before the default became
  # vector_scale=bounds at scale 1); kept until re-measured on the new default
  vector_scale: symlog
  loss_scales: {rec: 100.0}
  lr: 1.0e-3
  ac_lr: 3.0e-5
  warmup: 0
num_envs: 8
total_steps: 32000
train_ratio: 128
prefill: 6000
eval_every: 2000
eval_episodes: 20
log_every: 1000
checkpoint_every: 2000
target_success: 0.9
