# The demo scale: the shipped configs shrunk to finish on a 2-core CPU, on the built-in synthetic
# scenes. `oia ablations` on synthetic scenes composes these files after each row's config
# (`--config ROW --config run.yaml --config <component>.yaml ...`), and the demo's configs
# (configs/demo/) compose the same ones with `scale: ../scale/demo` (oia_lightning/cli/scale.py),
# so the demo's models are the suite's rows at this scale.
# This file applies to every run; a file named after a component's class, to every config that
# uses that class.
trainer:
  max_epochs: 10   # from the val curves of the full model, the global branch and the new heads
  accelerator: cpu
  log_every_n_steps: 10
model:
  optimizer:
    init_args:
      weight_decay: 0.001   # 800 scenes: chosen on val against the paper's 0.0001 (README)
  lr_scheduler:
    init_args:
      step_size: 7   # the learning rate cut /10 after 7 of the 10 epochs: chosen on val (docs/tables.md)
data:
  root: data/synthetic
  batch_size: 16
  num_workers: 2
