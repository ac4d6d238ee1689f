# Beyond the paper: the full model (paper/top10.yaml) with a scene branch, a light network trained with
# the OIA loss on each frame reduced to 180x320, its 7x7 map beside the global module's
# (oia_lightning/models/scene_branch.py). The frozen detector still runs once per frame (cached,
# the reduced frame with it); the branch trains at its own learning rate.
base: ../paper/top10.yaml
model:
  backbone:
    init_args:
      scene_image: [180, 320]
  scene_branch:
    class_path: oia_lightning.models.scene_branch.SceneBranch
    init_args:
      channels: [32, 64, 96, 128]
      out_channels: 64
  scene_branch_lr: 0.001
