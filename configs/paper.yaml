# The paper's training settings (ECCV 2020): 256 x 192, 2 sources, DepthNet -> RefineNet (DepthNet frozen)
# -> joint, 6 epochs each, Adam lr 1e-4, betas (0.9, 0.999), weight decay 1e-5, the paper's losses.
# Fill in data.train_windows / data.val_windows (cnmprep make-windows output), then:
#   cnmnet train configs/paper.yaml -o runs/paper
data:
  train_windows: ''
  val_windows: ''
  train_split: ''
  val_split: ''
  width: 256
  height: 192
  num_sources: 2
  preprocessing: exact
  depth_range: []
  augment: color_jitter
  jitter_brightness: 0.2
  jitter_contrast: 0.2
  num_workers: 2
  multiprocessing_context: ''
model:
  width: 1.0
  num_planes: 64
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
  lr: 0.0001
  betas:
  - 0.9
  - 0.999
  weight_decay: 1.0e-05
  grad_clip: 0.0
train:
  run_dir: runs/cnmnet
  stage: all
  epochs_depthnet: 6
  epochs_refinenet: 6
  epochs_joint: 6
  max_steps: 0
  batch_size: 4
  seed: 0
  device: auto
  amp: true
  channels_last: true
  log_every: 10
  val_every: 0
  val_batches: 0
  checkpoint_every: 500
  progress: true
  init_checkpoint: ''
  normal_supervision: cnm
