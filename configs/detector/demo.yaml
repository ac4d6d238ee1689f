# The demo's detector: the architecture `configs/scale/demo/FasterRCNNBackbone.yaml` freezes, a
# Faster R-CNN sized for the scenes' 224x384 frames (oia_lightning/models/detector_architectures.py:
# FPN levels at strides 8, 16 and 32, one anchor size a level), pre-trained from scratch (no
# download) on the synthetic scenes' boxes, light colours and lane markings, on a 2-core CPU in
# about four minutes (docs/detector.md). `make demo` runs it once and keeps the result
# (data/detector/demo.pt); by hand:
#   oia detector fit --config configs/detector/demo.yaml --out data/detector/demo.pt
#   python -m oia_lightning.experiments.demo --detector data/detector/demo.pt
base: bdd100k.yaml
experiment: oia-detector-demo
trainer:
  max_epochs: 4   # 400 steps of 8 scenes: every batch of the 800 scenes, four times
  check_val_every_n_epoch: 4   # = max_epochs: validated once, at the end
  accelerator: cpu
  precision: 32-true   # float32 on every CPU (bf16 is emulated, 11x slower, where the CPU lacks it)
  log_every_n_steps: 20
model:
  architecture: fasterrcnn_small_fpn
  weights_backbone: null
  min_size: null   # no resize: trained at the scenes' native 224x384, as the OIA backbone sees them
  max_size: null
  model_kwargs:    # sampling only (the exported weights are the architecture's own)
    box_batch_size_per_image: 64   # box samples per frame, not 512: 0.61 val mAP@0.5 against 0.14, in 0.49 s a step against 0.80 (docs/detector.md)
    rpn_pre_nms_top_n_train: 600   # the scenes hold about 5.5 objects: fewer proposals than COCO's 2000
    rpn_post_nms_top_n_train: 300
    rpn_pre_nms_top_n_test: 300    # val: 100 proposals a frame (the OIA model keeps at most 12)
    rpn_post_nms_top_n_test: 100
  optimizer:            # from scratch, AdamW gets further than SGD in a few hundred steps
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.002
      weight_decay: 0.0001
      fused: true   # the same update in one kernel over all parameters (docs/speed.md)
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.CosineAnnealingLR
    init_args:
      T_max: 400   # steps (scheduler_interval: step) = max_epochs x 100 batches
  scheduler_interval: step
  warmup_steps: 50
  recall_at: [5, 10, 12]   # 12: the most objects the demo's OIA models keep (configs/scale/demo)
  # The heads that teach the features what the explanations need (oia_lightning/detector/heads.py):
  # each light's colour on its RoI features, lane markings on the map the global module reads. At
  # weight 1 they cost the boxes half their val mAP@0.5 in 400 steps (0.31-0.36 against 0.63 without);
  # at 0.1 the boxes keep it and the lights their colour (docs/detector.md).
  colour_weight: 0.1
  lane_weight: 0.1
data:
  root: data/synthetic
  batch_size: 8
  num_workers: 0   # on 2 cores a loader process takes CPU from the step; decoding 8 small frames is quick
  hflip: 0.5
