# @package _global_
# Subprocess smoke tests (tests/test_recipes.py): seconds, not a meaningful policy.
name: smoke
env: {image_size: 32, max_steps: 20}
data: {n_episodes: 2}
model:
  horizons: {history: 2, horizon: 8, future_frames: 2, frame_stride: 4}
  num_steps: 2
train: {steps: 3, batch_size: 4, log_every: 1, checkpoint_every: 2, progress: false}
eval: {n_episodes: 2, n_action_steps: 4, max_steps: 8, num_envs: 1, domains: [original, tilt], adaol: {enabled: true, hook: {lr: 1.0e-3, lora: {rank: 2, layers: 1}}}}
baselines: {diffusion_actor: {enabled: true, steps: 3, num_steps: 5, batch_size: 4}}
