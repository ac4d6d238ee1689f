# The demo's detector: the architecture `configs/demo.yaml` freezes, pre-trained from scratch
# (no download) on the boxes of the synthetic scenes, small enough for a 2-core CPU.
# `make demo` runs it once and keeps the result (data/detector/demo.pt); by hand:
#   oia detector fit --config configs/detector/demo.yaml --out data/detector/demo.pt
#   python -m oia_lightning.demo --detector data/detector/demo.pt
base: bdd100k.yaml
experiment: oia-detector-demo
trainer:
  max_epochs: 2   # the demo's models scored as well on val as after 3 (docs/demo.md), a third less time
  limit_train_batches: 75   # of 100: 150 steps, each epoch a fresh draw of 600 of the 800 scenes (docs/demo.md)
  check_val_every_n_epoch: 2   # = max_epochs: validated once, at the end (a pass costs a fifth of an epoch)
  accelerator: cpu
  precision: auto   # bf16-mixed where the CPU runs bf16 natively, else 32-true (oia_lightning/precision.py)
  log_every_n_steps: 20
model:
  architecture: fasterrcnn_mobilenet_v3_large_320_fpn
  weights_backbone: null
  min_size: null   # no resize: trained at the scenes' native 224x384, as the OIA backbone sees them
  max_size: null
  anchor_sizes: [8, 16, 32, 64, 128]   # the scenes' objects are 8-100 px (the architecture's: 32-512)
  model_kwargs:    # sampling only (the exported weights are the architecture's own)
    box_batch_size_per_image: 16   # box samples per frame: the scenes hold about 5 objects
    rpn_pre_nms_top_n_train: 600
    rpn_post_nms_top_n_train: 300
    rpn_pre_nms_top_n_test: 300    # val: 100 proposals a frame (the OIA model keeps 50), not 1000:
    rpn_post_nms_top_n_test: 100   # the same val mAP, a val pass 30% shorter (docs/detector.md)
  optimizer:            # from scratch, AdamW gets further than SGD in a few hundred steps
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.001
      weight_decay: 0.0001
      fused: true   # the same update in one kernel over all parameters (docs/speed.md)
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.CosineAnnealingLR
    init_args:
      T_max: 2   # = max_epochs
  warmup_steps: 50
  # The heads that teach the features what the explanations need (oia_lightning/detector/heads.py):
  # each light's colour on its RoI features, lane markings on the map the global module reads.
  colour_weight: 1.0
  lane_weight: 1.0
data:
  root: data/synthetic
  batch_size: 8
  num_workers: 1
  hflip: 0.5
