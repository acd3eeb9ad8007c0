# The default Maze-v0 size (4x4 cells) with the default run's agent settings (rec scale,
# lr and ac_lr: default.yaml says why) and its ratio 128: longer episodes, more prefill.
# (At ratio 64 the policy collapsed: entropy 0.27 and eval success 0.0 after 1,250 updates.)
# Reached 90% greedy success at 64,000 env steps (14,002 updates, ~70 min on 2 idle cores).
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 4}
  max_steps: 200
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
total_steps: 64000
train_ratio: 128
prefill: 8000
eval_every: 4000
eval_episodes: 20
log_every: 1000
checkpoint_every: 4000
target_success: 0.9
