# A demo candidate beyond the paper: the scene-layout model with a trainable scene branch
# (beyond/layout_scene_branch.yaml, oia_lightning/models/scene_branch.py) at demo scale, the synthetic
# suite's top10_layout_branch row. `make demo` trains the candidates from the same feature cache.
base: ../beyond/layout_scene_branch.yaml
scale: ../scale/demo
experiment: oia-demo
