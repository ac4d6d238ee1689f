# Beyond the paper: the full model whose head also reads the scene's 7x7 layout (its 49
# positions) instead of only averaging it away.
base: ../paper/top10.yaml
model:
  head:
    class_path: oia_lightning.models.heads.LayoutOIAHead
