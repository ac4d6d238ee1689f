# Table 5 "local selector" (Wang et al. 2019): the selector scores each object's features alone,
# without the scene; the kept objects and the global features then go to the same head as the
# full model's (as in the authors' local-selector predictor).
base: top10.yaml
model:
  selector:
    class_path: oia_lightning.models.selectors.LocalSelector
    init_args:
      k: 10
