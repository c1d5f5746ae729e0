# PushT recipe: expert demonstrations -> tokenizer -> AWP offline -> evaluation -> results table.
# The `preset` group (preset/*.yaml) sets the sizes of a run; every field below can be overridden on
# the command line, e.g. `python recipes/pusht/main.py preset=small train.steps=3000`.
defaults:
  - _self_
  - preset: main          # main (the README main job) | pixels (pixel-only state) | small (the full CPU run) | smoke (tests)

name: main                 # run name: outputs/pusht/<name>/ (demos, checkpoints, logs), results/pusht/<name>.*
seed: 0
output_dir: outputs/pusht/${name}
results_dir: results/pusht
resume: false              # true: continue <output_dir>/checkpoints/last.pt (same data and seed); false: a fresh run deletes it and the CSV logs first
num_threads: 1             # torch intra-op threads (tiny models on a shared 2-core machine: 1 is fastest)
device: cpu                # cpu | cuda | auto
dist_timeout_s: 14400      # torchrun: how long the other ranks wait while rank 0 collects the demos or trains the tokenizer

env:
  name: pusht
  image_size: 32           # side of the rendered frames (32²: 2x the training steps of 64² in the budget)
  max_steps: 300           # PushT episode limit (demos and evaluation)
  obs_keys: [pixels, state]   # state = agent xy (paper-faithful); pixels carry the block
  block_pose_in_state: true   # PRIVILEGED: state = [agent xy, block x, y, angle]; false = pixel-only (paper)
  block_angle: cos_sin        # the angle in that state: cos_sin | radians (gym-pusht's unwrapped angle: the runs before 2026-12-15 d)

data:
  n_episodes: 80           # expert demonstrations (seeds first_seed, first_seed + 1, ...)
  first_seed: 100000       # DEMO_SEED_OFFSET: evaluation seeds 0 .. 99999 never overlap
  path: ${output_dir}/demos
  in_memory: true          # read the dataset into RAM (fast window gathers)
  expert_seed: 0           # the scripted expert's candidate sampler (part of the dataset request when not 0)
  normalizers: {action: minmax, state: minmax}

tokenizer:                 # E(.): kind + arguments of awp_rl.modules.tokenizers.make_tokenizer
  kind: pixel_patch        # pixel_patch (no training) | conv_autoencoder (trained below: needs train.steps > 0)
  patch: 8                 # pixel_patch's; ignored by the other kinds (tokenizer.kind=conv_autoencoder alone works)
  train:                   # only for trainable tokenizers
    steps: 0               # conv_autoencoder needs steps > 0 (e.g. tokenizer.train.steps=2000): with 0 the run stops
                           # with an error rather than freeze a random encoder; unused by pixel_patch
    batch_size: 64
    lr: 1.0e-3

model:
  preset: tiny             # stream sizes: tiny | small | paper | paper_sim (awp_rl.modules.config)
  sizes: {}                # per-stream StreamConfig overrides, e.g. {action_expert: {depth: 4}}
  horizons: {history: 2, horizon: 16, future_frames: 2, frame_stride: 4}   # T_c, T_a, T_f, k
  fusion: mmsa             # mmsa | concat | cross_attention
  num_steps: 10            # Euler sampling steps
  with_world_model: true
  known_attends_known: false
  x0_prediction: [world_model]   # streams predicting the clean sample (AdaWorldPolicy docs): the pixel-patch world
                                 # model cannot pass v's noise through its width; [] = v-prediction (the results before 2026-12-15)

loss:
  p_action: 0.9            # probability of mode I per sample (paper: both modes); 1.0 = no world-model loss
  time_sampling: logit_normal
  mode_split: bernoulli     # per-sample modes (paper); exact = p_action * B of them, fixed sizes (train.compile)

optim:
  lr: 6.0e-3
  betas: [0.9, 0.999]
  weight_decay: 0.0
  eps: 1.0e-8
  decay_steps: 0.3         # linear decay to final_lr_fraction over the last 30 % of the steps (or a step count)
  final_lr_fraction: 0.01  # paper: 1 %
  fused: false             # torch's fused AdamW kernel (faster at `small`; off: committed runs reproduce bit for bit)

train:
  steps: 4500
  batch_size: 64           # per process (DDP: global batch = batch_size * world size)
  grad_clip: 1.0
  ema_decay: 0.995
  bf16: false              # autocast bf16 on CPU: faster for `small`, slower for `tiny` (measured on AMX hosts; without AMX / AVX512-BF16 ~90x slower)
  compile: false           # torch.compile the blocks (needs loss.mode_split=exact); small, bf16, one core: 1.4-1.55x per step after 3.5-5 min compiling
  log_every: 25
  checkpoint_every: 500
  progress: true

eval:
  n_episodes: 50           # evaluation seeds first_seed .. first_seed + n - 1
  first_seed: 0
  domains: [original]      # original | texture | light | color | texture@<k> (one texture kept in every episode)
  n_action_steps: 8
  max_steps: 300
  num_envs: 10             # envs stepped together (one batched policy call)
  num_steps: null          # sampler steps at evaluation (null: model.num_steps)
  random_baseline: true
  sample_seed: 0            # seed of the policies' sampling noise (AdaOL trial i: sample_seed + i); another value = another draw
  score_key: null          # null: the reward (PushT score = mean of per-episode max reward)
  ablation_steps: []       # extra rows with these sampler steps, e.g. [2, 5, 20]
  adaol:                   # the AWP(ol) row: paper protocol (first half of the seeds adapt, the rest frozen)
    enabled: false
    adapt_fraction: 0.5
    # AdaOLHook arguments. paper: lr 5e-7 at 2B; layers capped at a stream's depth; max_relative_norm bounds
    # every adapter's ||s·B·A|| / ||W|| (null: no bound); lora.streams: adapt only these (null: every stream, the paper's)
    hook: {lr: 1.0e-4, updates_per_sample: 2, max_relative_norm: 0.1, lora: {rank: 16, layers: 4, streams: null}}

baselines:
  diffusion_actor:         # torchrl DiffusionActor (DDPM MLP) on low-dim state: the external reference row
    enabled: false
    steps: 5000            # main job's checkpoint, cos/sin state: 0.168 vs 0.143 with 2000 steps, batch 64, lr 3e-4
    lr: 1.0e-3             #   (the committed DiffusionActor rows before 2026-12-15 d used those)
    batch_size: 256
    num_steps: 100         # DDPM steps
    hidden: 256
    depth: 3

logger:
  backend: csv             # csv | tensorboard | wandb | none
  dir: ${output_dir}/logs

hydra:
  run:
    dir: ${output_dir}/hydra
  output_subdir: null
  job:
    chdir: false
