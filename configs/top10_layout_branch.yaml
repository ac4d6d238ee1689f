# Beyond the paper: the scene-layout model (top10_layout.yaml) with the scene branch of
# top10_branch.yaml: the head reads the 7x7 layout of both the global module's and the branch's map.
base: top10_branch.yaml
model:
  head:
    class_path: oia_lightning.models.heads.LayoutOIAHead
