# Fine-tuning on a real bench: one env, parallel actor/learner, adaptive ratio.
# Used by `microdreamer bench train --config BENCH.yaml [init_checkpoint=runs/sim/checkpoints/best.pt]`,
# which sets env to microdreamer/Bench-v0 and env_kwargs to the bench YAML.
preset: tiny
num_envs: 1
mode: parallel
min_ratio: 64
max_ratio: 1024
prefill: 500
eval_every: 1000
eval_episodes: 5
checkpoint_every: 500
# A bench steps 1-10 times a second: a progress line every 100 steps, not every 1,000.
log_every: 100
