# A smoke run (a few minutes on 2 cores): checks the whole pipeline, learns little.
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 2}
  max_steps: 50
preset: tiny
num_envs: 2
total_steps: 1200
train_ratio: 32
prefill: 400
eval_every: 600
eval_episodes: 3
log_every: 200
checkpoint_every: 600
