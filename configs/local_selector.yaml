# Table 5 "local selector" (Wang et al. 2019): objects scored and used without scene context.
base: top10.yaml
model:
  global_module: null
  selector:
    class_path: oia_lightning.models.selectors.LocalSelector
    init_args:
      k: 10
