# AWP on LIBERO (paper: LIBERO-10, 128x128 images, history T_c = 5, action horizon T_a = 20).
#
# Needs three things this machine does not have (main.py checks them first and names what is missing):
#   1. the `libero` package with its scene assets (git clone https://github.com/Lifelong-Robot-Learning/LIBERO
#      && pip install -e LIBERO; robosuite and bddl come with it) — only for evaluation (eval.enabled);
#   2. a LeRobot-format LIBERO dataset on disk (data.path: a folder with meta/info.json, e.g. a local copy
#      of lerobot/libero_10_image), read by awp_rl.data.loaders.load_lerobot;
#   3. optionally a T5 encoder folder (text.encoder_path) or precomputed task embeddings (text.embeddings):
#      LIBERO-10 tasks share scenes, so without text the policy cannot tell some of them apart.
#
#   python recipes/libero/main.py data.path=/data/libero_10_image                     # train + evaluate
#   python recipes/libero/main.py data.path=/data/libero_10_image eval.enabled=false  # train only

name: null                          # results file stem: <results_dir>/<name>.md|json (null: results)
seed: 0
output_dir: outputs/libero          # checkpoints, logs, the memory-mapped copy of the dataset
results_dir: results/libero         # the results table (written by evaluation)

env:
  suite: libero_10                  # a torchrl LiberoEnv suite: libero_10, libero_spatial, libero_object, libero_goal
  task_ids: null                    # null: every task of the suite
  image_size: 128                   # rendered camera size (also the size training frames are resized to)
  camera: agentview                 # -> pixels
  wrist_camera: robot0_eye_in_hand  # -> pixels_wrist (null: static camera only)
  proprio_keys: [robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos]
  state_format: axis_angle          # quat -> axis-angle (the 8-d state of the LeRobot LIBERO datasets); or raw
  max_steps: 520                    # LIBERO-10 episodes are long (OpenVLA uses 520)

data:
  path: null                        # REQUIRED: LeRobot dataset directory (holding meta/info.json)
  cache_dir: null                   # memory-mapped step storage (null: <output_dir>/data); reused when present
  key_map: {}                       # LeRobot column -> awp_rl key overrides (see load_lerobot)
  normalizers: {action: minmax, state: minmax}

text:
  embeddings: null                  # a torch file {task string: [L, D] tensor} (e.g. T5TextEncoder.encode, saved)
  encoder_path: null                # or a local T5 encoder folder (awp_rl.modules.text.T5TextEncoder)
  max_length: 32                    # tokens per instruction when encoding here

tokenizer:
  kind: conv_autoencoder
  latent_channels: 8
  downsample: 8
  train:
    steps: 2000
    batch_size: 64
    lr: 1e-3

model:
  preset: small
  horizons: {history: 5, horizon: 20, future_frames: 5, frame_stride: 4}  # paper: 20 imagined frames
  fusion: mmsa
  num_steps: 10
  known_attends_known: true

loss:
  p_action: 0.5

optim:
  lr: 1e-4
  betas: [0.9, 0.999]
  weight_decay: 0.0
  eps: 1.0e-8
  fused: false                      # torch's fused AdamW kernel
  decay_steps: 0.5                  # fraction of train.steps (or a count) of linear decay to final_lr_fraction
  final_lr_fraction: 0.01

train:
  steps: 20000
  batch_size: 16
  grad_clip: 1.0
  ema_decay: 0.999
  bf16: true
  log_every: 50
  checkpoint_every: 500
  resume: true                      # continue <output_dir>/checkpoints/last.pt; refused when it was trained on another
                                    # data.path / key_map / suite / cameras / text / seed (use one output_dir per
                                    # dataset) or past train.steps; false: train afresh, replacing that checkpoint and the logs

logger:
  backend: csv                      # csv | tensorboard | wandb | none

eval:
  enabled: true
  n_trials: 50                      # per task: LIBERO's 50 fixed initial states, in order
  n_action_steps: 10
  num_steps: null                   # sampler steps at test time (null: model.num_steps)

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null
  job:
    chdir: false
