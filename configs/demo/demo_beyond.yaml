# A demo candidate beyond the paper: the scene-layout model (beyond/layout.yaml, the head also reads
# the scene's 7x7 layout) at demo scale, the synthetic suite's top10_layout row.
# `make demo` trains the candidates beside demo.yaml from the same feature cache.
base: ../beyond/layout.yaml
scale: ../scale/demo
experiment: oia-demo
