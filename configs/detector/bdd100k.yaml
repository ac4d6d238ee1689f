# The paper's detector stage: Faster R-CNN trained on BDD100K's 10 detection classes at the
# native 720x1280 frame (no resize, as the frozen OIA backbone sees it), then exported for
# `configs/top10.yaml`:
#   oia detector fit --config configs/detector/bdd100k.yaml --data.root data/bdd100k --out data/detector/bdd100k.pt
#   oia fit --config configs/top10.yaml --model.backbone.init_args.weights data/detector/bdd100k.pt
# The ImageNet backbone (`weights_backbone`) is downloaded on first use; `null` trains from scratch.
seed_everything: 0
experiment: oia-detector
# last.ckpt every 2000 steps too (an epoch of BDD100K's 70k frames is about 17,500 at batch 4): a killed run loses at most that
checkpoint_every_n_steps: 2000
trainer:
  max_epochs: 12
  accelerator: auto
  devices: 1
  log_every_n_steps: 50
model:
  architecture: fasterrcnn_resnet50_fpn
  weights: null
  weights_backbone: IMAGENET1K_V1
  min_size: null   # no resize: the frame as served (BDD100K: 720x1280)
  max_size: null
  optimizer:
    class_path: torch.optim.SGD
    init_args:
      # torchvision's recipe: 0.02 for 16 images a step (8 GPUs x 2), scaled linearly to the
      # images of one step here: lr = 0.02 x batch_size x GPUs / 16 (batch 4 on one GPU: 0.005).
      lr: 0.005
      momentum: 0.9
      weight_decay: 0.0001
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.MultiStepLR
    init_args:
      milestones: [8, 11]
      gamma: 0.1
  warmup_steps: 1000
data:
  root: data/bdd100k
  batch_size: 4
  num_workers: 4
  hflip: 0.5
