# Table 4 "only global branch": the global module's scene features alone, no objects. As the
# authors' only-global predictor: the 7x7 scene averaged to one vector (as the full model's head
# averages it), linear 256 -> 128 with ReLU and dropout, then 128 -> 64 -> 4 actions and 128 -> 21.
base: top10.yaml
model:
  selector: null
  head:
    class_path: oia_lightning.models.heads.GlobalHead
    init_args:
      hidden: 128
      action_hidden: 64
      dropout: 0.2
      pool: avg
