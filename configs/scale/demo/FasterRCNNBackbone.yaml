# Demo scale, every config with the detector backbone: the demo's detector architecture, a
# Faster R-CNN sized for the scenes' 224x384 frames (FPN levels at strides 8, 16 and 32;
# oia_lightning/models/detector_architectures.py). `make demo` passes the detector it pre-trains on
# the scenes' labels (configs/detector/demo.yaml), and so does `oia ablations --detector FILE`; this
# file alone uses a random one (`weights: null`) and needs no download.
model:
  backbone:
    init_args:
      architecture: fasterrcnn_small_fpn
      weights: null
      max_objects: 12   # the scenes hold few objects; bounds the selector's work and the cache
      proposals: 50     # the box head scores the best 50 region proposals, not 1000: the cache takes half the time
      scene_image: [112, 192]   # half-size frames cached for the scene branch rows: one cache for every row
