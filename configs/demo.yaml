# The demo's paper model: the full model (top10.yaml) at demo scale (configs/scale/demo/), the
# same run as the synthetic suite's top10 row, small enough for a 2-core CPU. `make demo` passes
# the detector it pre-trains on the scenes' labels; this file alone uses a random one
# (`weights: null`) and needs no download.
base: [top10.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/TopKSelector.yaml, scale/demo/OIAHead.yaml]
experiment: oia-demo
