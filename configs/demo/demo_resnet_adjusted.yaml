# The demo's candidate beyond the paper: the ResNet scene branch model with drop-path on its read-out,
# its explanations decided by their training odds (beyond/layout_resnet_adjusted.yaml) at demo scale,
# the synthetic suite's top10_layout_resnet_adjusted row. `make demo` trains the candidates beside
# demo.yaml from the same feature cache.
base: ../beyond/layout_resnet_adjusted.yaml
scale: ../scale/demo
experiment: oia-demo
