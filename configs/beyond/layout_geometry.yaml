# Beyond the paper: the full model with both object geometry and the scene-layout head.
base: ../paper/top10.yaml
model:
  geometry:
    class_path: oia_lightning.models.geometry.ObjectGeometry
  head:
    class_path: oia_lightning.models.heads.LayoutOIAHead
