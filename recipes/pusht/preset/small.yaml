# @package _global_
# The full `small` run (issue 6, acceptance 3; measured in part: recipes/pusht/README.md): small streams (17.1 M world model + 8.9 M action
# expert), 64² frames, bf16 autocast (1.3x faster than fp32 on the AMX hosts: 1.8 vs 2.4 s per batch-32 step on
# one core; ~90x slower on CPUs without AVX512-BF16 / AMX, where train.bf16=false), 200 demonstrations, all four domains with AWP and AWP(ol), the sampling-steps ablation
# and the DiffusionActor reference. Ablation runs (one training each): see recipes/pusht/README.md.
name: small
env: {image_size: 64}
data: {n_episodes: 200}
model:
  preset: small
  horizons: {history: 2, horizon: 16, future_frames: 4, frame_stride: 4}
loss: {p_action: 0.5}      # both modes, as in the paper
optim: {lr: 1.0e-3, fused: true}
train: {steps: 2500, batch_size: 32, bf16: true, checkpoint_every: 250, ema_decay: 0.999}
eval:
  n_episodes: 30
  domains: [original, texture, light, color]
  ablation_steps: [2, 5, 20]
  adaol: {enabled: true}
baselines: {diffusion_actor: {enabled: true}}
