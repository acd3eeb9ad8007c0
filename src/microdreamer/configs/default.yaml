# The default run of `microdreamer train` (and `make run`): the tiny DreamerV3 on a 2x2
# maze with the calibrated bench physics, sized for a 2-core CPU (about 10 minutes).
# The world model here encodes and decodes the position vectors (agent_xy, target_xy),
# which fix the state on a fixed layout and cost a quarter of an image model's update
# (0.28 s against 0.9 s at 16x32 on the dev CPU). For the lab's image-only agent, set
# agent.encoder_keys=[image] agent.decoder_keys=[image].
# Every key is a TrainConfig field; override with key=value.
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 2}
  max_steps: 60
preset: tiny
agent:
  encoder_keys: [agent_xy, target_xy]
  decoder_keys: [agent_xy, target_xy]
  lr: 3.0e-4      # DreamerV3's 4e-5 with 1000 warm-up updates is tuned for far longer runs
  warmup: 0
num_envs: 4
total_steps: 10000
train_ratio: 64
prefill: 1000
eval_every: 2000
eval_episodes: 20
log_every: 500
checkpoint_every: 2000
target_success: 0.9
