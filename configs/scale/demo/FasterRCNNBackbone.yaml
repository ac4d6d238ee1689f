# Demo scale, every config with the detector backbone: a small detector (MobileNetV3-FPN) on the
# scenes' 224x384 frames. `make demo` passes the detector it pre-trains on the scenes' labels
# (configs/detector/demo.yaml), and so does `oia ablations --detector FILE`; this file alone uses a
# random one (`weights: null`) and needs no download.
model:
  backbone:
    init_args:
      architecture: fasterrcnn_mobilenet_v3_large_320_fpn
      weights: null
      max_objects: 12   # the scenes hold few objects; bounds the selector's work and the cache
      proposals: 50     # the box head scores the best 50 region proposals, not 150: the cache takes half the time
      scene_image: [112, 192]   # half-size frames cached for the scene branch rows: one cache for every row
