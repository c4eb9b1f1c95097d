# The learning run's model (make learn, benchmarks/learn.py): the demo's 1/8-width model at 96 x 64 on many
# synthetic rooms, DepthNet alone, 1000 steps, Adam lr 1e-3 with cosine decay, validated every 100 steps.
#   cnmnet train configs/learn.yaml --train-windows learn_out/data/train.jsonl --val-windows learn_out/data/val.jsonl -o runs/learn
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
  verify: false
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
  lr_schedule: cosine
train:
  run_dir: runs/cnmnet
  stage: depthnet
  epochs_depthnet: 1000
  epochs_refinenet: 1000
  epochs_joint: 1000
  max_steps: 1000
  batch_size: 4
  seed: 0
  device: auto
  amp: true
  channels_last: true
  log_every: 20
  val_every: 100
  val_batches: 0
  checkpoint_every: 250
  progress: true
  init_checkpoint: ''
  init_depth_bias: median
  normal_supervision: cnm
