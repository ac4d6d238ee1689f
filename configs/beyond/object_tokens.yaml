# Beyond the paper: explanations that go through the objects (oia_lightning/models/object_tokens.py).
# Every kept object (up to 100, with its box, class and score) is a token; each of the 14
# explanations that objects cause is scored per object and pooled over the frame's objects (a
# smooth maximum), so without objects they are off; the scene's 7x7 map gives the other 7
# explanations and, with all 21, the actions. Each explanation's positives weigh (negatives /
# positives) ** 0.5 in the loss (as layout_resnet_balanced.yaml): at demo scale, chosen on val
# over the unweighted loss (val action mF1 0.845 against 0.846, explanation mF1 0.510 against 0.384;
# docs/explanations.md).
base: ../paper/top10.yaml
model:
  explanation_balance: 0.5
  selector:
    class_path: oia_lightning.models.selectors.AllObjectsSelector
    init_args:
      k: 100
  geometry:
    class_path: oia_lightning.models.geometry.ObjectGeometry
  head:
    class_path: oia_lightning.models.object_tokens.ObjectTokenHead
    init_args:
      hidden: 128
      dropout: 0.2
      pool: lse
      temperature: 1.0
