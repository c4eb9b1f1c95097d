# A small model for a CPU: 1/8 width, 16 planes, 96 x 64, 150 steps per stage (lr 1e-3), depth heads
# initialised at the median training depth (about 100 s on 2 idle cores).
#   cnmnet train configs/demo.yaml --train-windows demo_out/windows/train.jsonl -o demo_out/run
data:
  train_windows: ''
  val_windows: ''
  train_split: ''
  val_split: ''
  width: 96
  height: 64
  num_sources: 2
  preprocessing: exact
  depth_range: []
  augment: color_jitter
  jitter_brightness: 0.2
  jitter_contrast: 0.2
  num_workers: 0
  multiprocessing_context: ''
model:
  width: 0.125
  num_planes: 16
  min_inverse_depth: 0.1
  max_inverse_depth: 3.0
  idepth_scale: 3.0
  pixel_convention: centred
loss:
  form: paper
  normal_weight: 1.0
  refine_normal_weight: 1.0
  occlusion_weight: 0.2
  probability_weight: 5.0
  normal_window: 9
  depth_scales: 4
optim:
  lr: 0.001
  betas:
  - 0.9
  - 0.999
  weight_decay: 1.0e-05
  grad_clip: 0.0
train:
  run_dir: runs/cnmnet
  stage: all
  epochs_depthnet: 100
  epochs_refinenet: 100
  epochs_joint: 100
  max_steps: 150
  batch_size: 4
  seed: 0
  device: auto
  amp: true
  channels_last: true
  log_every: 10
  val_every: 0
  val_batches: 0
  checkpoint_every: 50
  progress: true
  init_checkpoint: ''
  init_depth_bias: median
  normal_supervision: cnm
