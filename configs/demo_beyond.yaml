# The demo's model beyond the paper: configs/demo.yaml (the full model at demo scale) whose head
# also reads the scene's 7x7 layout (the best new row of the synthetic suite, README).
# `make demo` trains it beside demo.yaml from the same feature cache.
base: demo.yaml
experiment: oia-demo
model:
  head:
    class_path: oia_lightning.models.heads.LayoutOIAHead
    init_args:
      dropout: 0.5
