# The default run's 2x2 maze with the lab's observation: the world model encodes and
# decodes the 64x64 camera image only (no position vectors), at the reconstruction scale
# of the reference (1). The other agent settings are the default run's (default.yaml says
# why). An update costs ~3x the vector model's (a conv encoder and decoder): with
# agent.amp=bf16 (CPUs with AVX512-BF16 or AMX) it reached 90% at 16k env steps in 19 min
# on the 2-core dev machine; a float32 update of this size takes ~1.6x as long
# (benchmarks/agent_speed.py, tiny preset).
env: microdreamer/Maze-v0
env_kwargs:
  layout_kwargs: {cells: 2}
  max_steps: 60
preset: tiny
agent:
  encoder_keys: [image]
  decoder_keys: [image]
  lr: 1.0e-3
  ac_lr: 3.0e-5
  warmup: 0
num_envs: 8
total_steps: 32000
train_ratio: 128
prefill: 4000
eval_every: 2000
eval_episodes: 20
log_every: 1000
checkpoint_every: 2000
target_success: 0.9
