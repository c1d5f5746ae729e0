# @package _global_
# The full `small` run (issue 6, acceptance 3): small streams (17 M world model + 8.8 M action
# expert), bf16 autocast, 200 demonstrations, all four domains with AWP and AWP(ol), the sampling-
# steps ablation. Baseline/ablation runs: see recipes/pusht/README.md.
name: small
data: {n_episodes: 200}
model:
  preset: small
  horizons: {history: 2, horizon: 16, future_frames: 4, frame_stride: 4}
optim: {lr: 1.0e-3}
train: {steps: 6000, batch_size: 32, bf16: true, checkpoint_every: 500, ema_decay: 0.999}
eval:
  n_episodes: 30
  domains: [original, texture, light, color]
  ablation_steps: [2, 5, 20]
  adaol: {enabled: true}
