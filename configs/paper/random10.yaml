# Table 4 "random selection": 10 objects chosen at random instead of by the selector.
base: top10.yaml
model:
  selector:
    class_path: oia_lightning.models.selectors.RandomSelector
    init_args:
      k: 10
