# The default Maze-v0 size (4x4 cells) with the default run's agent settings (see
# default.yaml for why): longer episodes, more prefill, ratio 64. About 40 min on 2 cores.
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 4}
  max_steps: 200
preset: tiny
agent:
  encoder_keys: [agent_xy, target_xy]
  decoder_keys: [agent_xy, target_xy]
  # Positions are fractions of the chip; a 1 px error is ~0.01, whose squared error is far
  # below the KL terms, so at scale 1 the model drops the position detail that walls and
  # rewards depend on. Scale 100 keeps it (only vectors are decoded here).
  loss_scales: {rec: 100.0}
  # DreamerV3's 4e-5 with 1000 warm-up updates is tuned for ~1M updates; this run has ~1k.
  # The world model learns fast (1e-3) while the actor and critic move slowly (3e-5), so
  # the policy keeps exploring until imagined rewards are right instead of committing to
  # the model's early errors (wall pushing, then standing still).
  lr: 1.0e-3
  ac_lr: 3.0e-5
  warmup: 0
num_envs: 8
total_steps: 60000
train_ratio: 64
prefill: 8000
eval_every: 4000
eval_episodes: 20
log_every: 1000
checkpoint_every: 4000
target_success: 0.9
