# The demo's model beyond the paper: configs/demo.yaml (the full model at demo scale) whose kept
# objects carry their geometry and whose head reads the scene's 7x7 layout. `make demo` trains
# it beside demo.yaml from the same feature cache.
base: demo.yaml
experiment: oia-demo
model:
  geometry:
    class_path: oia_lightning.models.geometry.ObjectGeometry
  head:
    class_path: oia_lightning.models.heads.LayoutOIAHead
    init_args:
      dropout: 0.5
