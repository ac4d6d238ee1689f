# A demo candidate beyond the paper: the scene-layout model at demo scale (demo_beyond.yaml) with
# a scene branch (oia_lightning/models/scene_branch.py) on each frame reduced to 112x192.
# `make demo` trains it beside the other candidates from the same feature cache.
base: demo_beyond.yaml
model:
  backbone:
    init_args:
      scene_image: [112, 192]
  scene_branch:
    class_path: oia_lightning.models.scene_branch.SceneBranch
    init_args:
      channels: [32, 64, 96, 128]
      out_channels: 64
  scene_branch_lr: 0.001
