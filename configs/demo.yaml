# The demo: the full model on the built-in synthetic scenes, small enough for a 2-core CPU.
# A small detector (MobileNetV3-FPN); `make demo` passes the detector it pre-trains on the
# scenes' boxes, while this file alone uses a random one (`weights: null`) and needs no download.
base: top10.yaml
experiment: oia-demo
trainer:
  max_epochs: 10   # as the synthetic suite (ablations.DEMO_EPOCHS)
  accelerator: cpu
  log_every_n_steps: 10
model:
  backbone:
    init_args:
      architecture: fasterrcnn_mobilenet_v3_large_320_fpn
      weights: null
      max_objects: 12   # the scenes hold few objects; bounds the selector's work and the cache
      proposals: 50     # the box head scores the best 50 region proposals, not 150: the cache takes half the time
      scene_image: [112, 192]   # half-size frames cached for the scene branch of demo_branch.yaml (unused here)
  # Narrower trainable layers than the paper's, so an epoch takes seconds on a 2-core CPU.
  global_module:
    init_args:
      hidden_channels: 128
      out_channels: 64
  selector:
    init_args:
      k: 5
      hidden: [32, 16]
  head:
    init_args:
      dropout: 0.5      # 800 scenes: the head overfits within a few epochs
  optimizer:
    init_args:
      weight_decay: 0.001
  lr_scheduler:
    init_args:
      step_size: 10
data:
  root: data/synthetic
  batch_size: 16
  num_workers: 2
