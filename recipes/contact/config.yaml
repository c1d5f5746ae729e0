# Contact recipe: the MuJoCo wiping task with a wrist force/torque sensor (awp_rl/envs/contact.py).
# Expert demonstrations (force-feedback wiping) -> AWP with the force predictor -> evaluation in the
# nominal domain and under physical shifts. Fields as in recipes/pusht/config.yaml.
defaults:
  - _self_
  - preset: main          # main | smoke (tests)

name: main
seed: 0
output_dir: outputs/contact/${name}
results_dir: results/contact
resume: false              # true: continue <output_dir>/checkpoints/last.pt (same data and seed); false: a fresh run deletes it and the CSV logs first
num_threads: 1
device: cpu
dist_timeout_s: 14400      # torchrun: how long the other ranks wait while rank 0 collects the demos or trains the tokenizer

env:
  name: contact
  image_size: 32           # static + wrist camera
  cameras: [static, wrist] # -> pixels, pixels_wrist (two views of the world model)
  max_steps: 200           # 10 s at 20 Hz

data:
  n_episodes: 20
  first_seed: 100000       # evaluation seeds 0 .. 99999
  path: ${output_dir}/demos
  in_memory: true
  expert: {}               # ContactExpert arguments (target_force, speed, tare, ...); those differing from its
                           # defaults are part of the dataset's request: other settings recollect the demos
  normalizers:
    action: minmax
    state: minmax
    force: {type: quantile, q_low: 0.01, q_high: 0.99}   # paper: quantile scaling for force

tokenizer:
  kind: pixel_patch        # pixel_patch (no training) | conv_autoencoder (needs train.steps > 0)
  patch: 8                 # pixel_patch's; ignored by the other kinds
  train: {steps: 0, batch_size: 64, lr: 1.0e-3}   # conv_autoencoder: steps > 0 required (0 stops: a random encoder)

model:
  preset: tiny
  sizes: {}
  horizons: {history: 2, horizon: 16, future_frames: 2, frame_stride: 4}
  fusion: mmsa
  num_steps: 10
  with_world_model: true
  with_force: true         # the force predictor stream; false = the "without force predictor" row
  known_attends_known: false
  x0_prediction: [world_model]   # streams predicting the clean sample (AdaWorldPolicy docs): with v-prediction the
                                 # pixel-patch world model's imagination stays noise; [] = the results before 2026-12-15

loss:
  p_action: 0.9
  time_sampling: logit_normal
  mode_split: bernoulli     # per-sample modes (paper); exact = p_action * B of them, fixed sizes (train.compile)

optim:
  lr: 3.0e-3
  betas: [0.9, 0.999]
  weight_decay: 0.0
  eps: 1.0e-8
  decay_steps: 0.3
  final_lr_fraction: 0.01
  fused: false             # torch's fused AdamW kernel (faster at `small`; off: committed runs reproduce bit for bit)

train:
  steps: 3000
  batch_size: 64
  grad_clip: 1.0
  ema_decay: 0.995
  bf16: false
  compile: false           # torch.compile the blocks (needs loss.mode_split=exact); small, bf16, one core: 1.4-1.55x per step after 3.5-5 min compiling
  log_every: 25
  checkpoint_every: 500
  progress: true

eval:
  n_episodes: 10
  first_seed: 0
  domains: [original, tilt, friction, mass]   # physical shifts: tilted board, slippery board, heavier eraser
  n_action_steps: 8
  max_steps: 200
  num_envs: 5
  num_steps: null
  random_baseline: true
  sample_seed: 0            # seed of the policies' sampling noise (AdaOL trial i: sample_seed + i); another value = another draw
  score_key: coverage       # score = per-episode max of the erased fraction (the reward is its increase)
  ablation_steps: []
  adaol:                   # the AWP(ol) row: paper protocol (first half of the seeds adapt, the rest frozen)
    enabled: false
    adapt_fraction: 0.5
    # AdaOLHook arguments. paper: lr 5e-7 at 2B; layers capped at a stream's depth; max_relative_norm bounds
    # every adapter's ||s·B·A|| / ||W|| (null: no bound); lora.streams: adapt only these (null: every stream, the paper's)
    hook: {lr: 1.0e-4, updates_per_sample: 2, max_relative_norm: 0.1, lora: {rank: 16, layers: 4, streams: null}}

baselines:
  diffusion_actor:         # torchrl DiffusionActor (DDPM MLP) on low-dim state: the external reference row
    enabled: false
    steps: 2000
    lr: 3.0e-4
    batch_size: 64
    num_steps: 100         # DDPM steps
    hidden: 256
    depth: 3

logger:
  backend: csv
  dir: ${output_dir}/logs

hydra:
  run:
    dir: ${output_dir}/hydra
  output_subdir: null
  job:
    chdir: false
