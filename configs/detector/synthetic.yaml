# The synthetic suite's detector: the demo's detector (demo.yaml: the architecture the demo scale
# freezes, both heads) trained four times as long, for runs that are not held to the demo's
# 10 minutes (18 minutes on a 2-core CPU without bf16, docs/detector.md: val mAP@0.5 0.834):
#   oia detector fit --config configs/detector/synthetic.yaml --out data/detector/synthetic.pt
#   oia ablations --detector data/detector/synthetic.pt ...
base: demo.yaml
trainer:
  max_epochs: 16   # 1600 steps of 8 scenes
  check_val_every_n_epoch: 4
model:
  lr_scheduler:
    init_args:
      T_max: 1600   # steps = max_epochs x 100 batches
  warmup_steps: 100
