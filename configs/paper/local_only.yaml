# Table 4 "only local branch": no global module; the head sees 10 objects alone. As the
# authors' only-local predictor, the 10 are drawn at random among the detections (it has no
# selector, which scores objects against the scene), with the full model's head: `hard: true`
# keeps the scores off the features (no soft gate), as the release does.
base: top10.yaml
model:
  global_module: null
  selector:
    class_path: oia_lightning.models.selectors.RandomSelector
    init_args:
      k: 10
      hard: true
