# A demo candidate beyond the paper: the ResNet scene branch model with drop-path on its read-out and
# explanations weighted by their rarity (beyond/layout_resnet_balanced.yaml) at demo scale, the synthetic
# suite's top10_layout_resnet_balanced row. `make demo` trains the candidates beside demo.yaml from the
# same feature cache.
base: ../beyond/layout_resnet_balanced.yaml
scale: ../scale/demo
experiment: oia-demo
