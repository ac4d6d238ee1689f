# The demo's paper model: the full model (paper/top10.yaml) at demo scale (configs/scale/demo/), the
# same run as the synthetic suite's top10 row, small enough for a 2-core CPU. `make demo` passes
# the detector it pre-trains on the scenes' labels; this file alone uses a random one
# (`weights: null`) and needs no download.
base: ../paper/top10.yaml
scale: ../scale/demo
experiment: oia-demo
