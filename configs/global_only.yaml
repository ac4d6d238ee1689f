# Table 4 "only global branch": the global module's scene features alone, no objects.
base: top10.yaml
model:
  selector: null
  head:
    class_path: oia_lightning.models.heads.GlobalHead
    init_args:
      hidden: 256
      dropout: 0.2
      pool: flatten
