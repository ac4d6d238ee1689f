# Beyond the paper: label queries. One learned query per label (4 actions, 21 explanations)
# attends over every object (up to 100, with its box, class and score) and the global module's
# 49 scene positions (a transformer decoder); each query gives its label's logit. The idea behind
# the best published BDD-OIA results, on the paper's inputs: it trains from the same cache.
base: ../paper/top10.yaml
model:
  selector:
    class_path: oia_lightning.models.selectors.AllObjectsSelector
    init_args:
      k: 100
  geometry:
    class_path: oia_lightning.models.geometry.ObjectGeometry
  head:
    class_path: oia_lightning.models.heads.LabelQueryHead
