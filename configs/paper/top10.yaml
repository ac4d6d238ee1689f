# The paper's full model (Table 4/5 "top-10"): frozen Faster R-CNN on the native 720x1280
# frame, global module, top-10 selector, OIA head, lambda = 1; Adam 1e-3, StepLR /10 every
# 10 epochs, 50 epochs, batch 2. Every other model config starts from this file (`base:`).
#
# The paper's detector was trained on BDD100K boxes; `weights: DEFAULT` is torchvision's COCO
# detector. For the paper's setting, train one with `oia detector fit` and pass its export:
#   --model.backbone.init_args.weights path/to/detector.pt
seed_everything: 0
experiment: oia
trainer:
  max_epochs: 50
  # The same seed gives the same run: without it two CPU fits of one config on one machine part
  # after an epoch or two (docs/training.md). `warn`: an op with no deterministic kernel (on a
  # GPU, some) warns instead of failing.
  deterministic: warn
  accelerator: auto
  devices: 1
  log_every_n_steps: 50
model:
  backbone:
    class_path: oia_lightning.models.backbones.FasterRCNNBackbone
    init_args:
      architecture: fasterrcnn_resnet50_fpn
      weights: DEFAULT
      score_threshold: 0.4
      min_objects: 10
      max_objects: 100
  global_module:
    class_path: oia_lightning.models.global_module.GlobalModule
    init_args:
      hidden_channels: 512
      out_channels: 256
      pool_size: 7
  selector:
    class_path: oia_lightning.models.selectors.TopKSelector
    init_args:
      k: 10
      hard: false
  head:
    class_path: oia_lightning.models.heads.OIAHead
    init_args:
      hidden: 256
      action_hidden: 64
      dropout: 0.2
  explanation_weight: 1.0   # lambda
  action_weight: 1.0
  action_pos_weight: [1.0, 1.0, 2.0, 2.0]
  optimizer:
    class_path: torch.optim.Adam
    init_args:
      lr: 0.001
      weight_decay: 0.0001
      fused: true   # the same update in one kernel over all parameters (docs/speed.md)
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.StepLR
    init_args:
      step_size: 10
      gamma: 0.1
data:
  root: data/bdd-oia
  batch_size: 2
  num_workers: 2
  image_size: null   # native 720x1280, no resize (the paper)
