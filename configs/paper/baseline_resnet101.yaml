# Table 5 baseline: an ImageNet ResNet-101 on the 224x224 image, two linear heads (4 and 21).
base: top10.yaml
model:
  backbone:
    class_path: oia_lightning.models.backbones.ResNetBackbone
    init_args:
      architecture: resnet101
      weights: DEFAULT
      input_size: [224, 224]
      frozen: false
  global_module: null
  selector: null
  head:
    class_path: oia_lightning.models.heads.GlobalHead
    init_args:
      hidden: null
      pool: avg
