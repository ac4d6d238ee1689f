# Beyond the paper: the full model whose kept objects also carry their box (normalised position
# and size), class and score, embedded and added to each slot's features.
base: ../paper/top10.yaml
model:
  geometry:
    class_path: oia_lightning.models.geometry.ObjectGeometry
