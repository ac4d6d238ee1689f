# A demo candidate beyond the paper: the scene-layout model with a ResNet-18 scene branch
# (top10_layout_resnet.yaml) at demo scale, the synthetic suite's top10_layout_resnet row.
# `make demo` trains the candidates beside demo.yaml from the same feature cache.
base: [top10_layout_resnet.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/TopKSelector.yaml, scale/demo/ResNetSceneBranch.yaml, scale/demo/LayoutOIAHead.yaml]
experiment: oia-demo
