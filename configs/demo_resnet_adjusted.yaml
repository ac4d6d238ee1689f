# The demo's candidate beyond the paper: the ResNet scene branch model with drop-path on its read-out,
# its explanations decided by their training odds (top10_layout_resnet_adjusted.yaml) at demo scale,
# the synthetic suite's top10_layout_resnet_adjusted row. `make demo` trains the candidates beside
# demo.yaml from the same feature cache.
base: [top10_layout_resnet_adjusted.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/TopKSelector.yaml, scale/demo/ResNetSceneBranch.yaml, scale/demo/LayoutOIAHead.yaml]
experiment: oia-demo
