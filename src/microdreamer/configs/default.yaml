# The default run of `microdreamer train` (and `make run`): the tiny DreamerV3 on a 2x2
# maze with the calibrated bench physics, sized for a 2-core CPU (about 10-15 minutes without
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
  # DreamerV3's 4e-5 with 1000 warm-up updates is tuned for ~1M updates; this run has ~1k
  # (at 4e-5 it ended at 0.05 greedy success after 16k env steps). The vector decoder's
  # two-hot loss (agent.vector_scale=bounds, the default) needs no loss scale and lets the
  # actor and critic share the world model's rate (the symlog MSE needed rec=100 and a slow
  # ac_lr=3e-5 so the policy did not commit to the model's early errors).
  lr: 1.0e-3
  warmup: 0
  # The world model trains alone on the prefill first, the updates the ratio owes its 4,000
  # steps (1,000) at once, before the policy acts. Without it the actor committed to one
  # action within ~250 updates of a model that did not yet know the robot's position (README,
  # "Learning"); with it Racetrack-v0 reached 90% in 5 of 6 runs of 16k env steps (without:
  # 1 of 3) and this run 1.00 at 6,000 env steps (8,000-12,000 without).
  wm_head_start: prefill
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
