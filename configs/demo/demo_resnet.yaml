# A demo candidate beyond the paper: the scene-layout model with a ResNet-18 scene branch
# (beyond/layout_resnet.yaml) at demo scale, the synthetic suite's top10_layout_resnet row.
# `make demo` trains the candidates beside demo.yaml from the same feature cache.
base: ../beyond/layout_resnet.yaml
scale: ../scale/demo
experiment: oia-demo
