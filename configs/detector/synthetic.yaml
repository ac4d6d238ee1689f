# The synthetic suite's detector: the demo's detector (demo.yaml: the architecture the demo scale
# freezes, both heads) trained ten times as long, for runs that are not held to the demo's
# 15 minutes (about 20 minutes on a 2-core CPU with native bf16):
#   oia detector fit --config configs/detector/synthetic.yaml --out data/detector/synthetic.pt
#   oia ablations --detector data/detector/synthetic.pt ...
base: demo.yaml
trainer:
  max_epochs: 15
  limit_train_batches: null   # every batch: 100 of 8 scenes an epoch, 1500 steps
  check_val_every_n_epoch: 5
model:
  lr_scheduler:
    init_args:
      T_max: 15   # = max_epochs
  warmup_steps: 100
