# A demo candidate beyond the paper: the scene-layout model (top10_layout.yaml, the head also reads
# the scene's 7x7 layout) at demo scale, the synthetic suite's top10_layout row.
# `make demo` trains the candidates beside demo.yaml from the same feature cache.
base: [top10_layout.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/TopKSelector.yaml, scale/demo/LayoutOIAHead.yaml]
experiment: oia-demo
