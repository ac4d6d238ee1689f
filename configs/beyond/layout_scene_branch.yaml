# Beyond the paper: the scene-layout model (layout.yaml) with the scene branch of
# scene_branch.yaml: the head reads the 7x7 layout of both the global module's and the branch's map.
base: scene_branch.yaml
model:
  head:
    class_path: oia_lightning.models.heads.LayoutOIAHead
