# The demo: the full model on the built-in synthetic scenes, small enough for a 2-core CPU.
# A small detector (MobileNetV3-FPN); `make demo` passes the detector it pre-trains on the
# scenes' boxes, while this file alone uses a random one (`weights: null`) and needs no download.
base: top10.yaml
experiment: oia-demo
trainer:
  max_epochs: 8
  accelerator: cpu
  log_every_n_steps: 10
model:
  backbone:
    init_args:
      architecture: fasterrcnn_mobilenet_v3_large_320_fpn
      weights: null
  selector:
    init_args:
      k: 5
  lr_scheduler:
    init_args:
      step_size: 6
data:
  root: data/synthetic
  batch_size: 16
  num_workers: 2
