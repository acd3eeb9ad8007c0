# The default run of `microdreamer train` (and `make run`): the tiny DreamerV3 on a 2x2
# maze with the calibrated bench physics, sized for a 2-core CPU (about 15 minutes without
# AMX; it stops early once a greedy evaluation reaches 90% success).
# The world model encodes and decodes the position vectors (agent_xy, target_xy), which
# fix the state on a fixed layout and cost a quarter of an image model's update. The lab's
# image-only agent on the same maze: configs/maze_image.yaml (90% at 16k env steps).
# Every key is a TrainConfig field; override with key=value.
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 2}
  max_steps: 60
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
total_steps: 16000
# Batch 16 x 16 at ratio 64: the same updates per env step as 16 x 32 at ratio 128, which
# the run learned with too (90% at 10,000 env steps either way), at ~0.6 instead of ~0.9-1.0
# s per update on a 2-core CPU without AMX (benchmarks/default_run_speed.py): the episodes
# are 60 steps, and the imagination from every replayed state is most of an update.
batch_length: 16
train_ratio: 64
prefill: 4000
# Evaluated every 1,000 env steps (5 s each) so the run stops soon after it reaches 90%.
eval_every: 1000
eval_episodes: 20
log_every: 1000
checkpoint_every: 2000
target_success: 0.9
