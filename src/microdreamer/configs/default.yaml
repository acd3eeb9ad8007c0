# The default run of `microdreamer train` (and `make run`): the tiny DreamerV3 on a small
# maze, sized for a 2-core CPU. Every key is a TrainConfig field; override with key=value.
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 2}
  max_steps: 100
preset: tiny
num_envs: 4
total_steps: 20000
train_ratio: 64
prefill: 2000
eval_every: 2500
eval_episodes: 20
log_every: 500
checkpoint_every: 2500
target_success: 0.9
