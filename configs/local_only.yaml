# Table 4 "only local branch": no global features; all objects averaged into one.
base: top10.yaml
model:
  global_module: null
  selector:
    class_path: oia_lightning.models.selectors.AllObjectsPooled
