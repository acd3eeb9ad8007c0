# Fine-tuning on a real bench: one env, parallel actor/learner, adaptive ratio.
# Use with: microdreamer train --config bench env_kwargs=... init_checkpoint=runs/sim/checkpoints/best.pt
preset: tiny
num_envs: 1
mode: parallel
min_ratio: 64
max_ratio: 1024
prefill: 500
eval_every: 1000
eval_episodes: 5
checkpoint_every: 500
