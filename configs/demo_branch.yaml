# A demo candidate beyond the paper: the scene-layout model with a trainable scene branch
# (top10_layout_branch.yaml, oia_lightning/models/scene_branch.py) at demo scale, the synthetic
# suite's top10_layout_branch row. `make demo` trains the candidates from the same feature cache.
base: [top10_layout_branch.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/TopKSelector.yaml, scale/demo/LayoutOIAHead.yaml]
experiment: oia-demo
