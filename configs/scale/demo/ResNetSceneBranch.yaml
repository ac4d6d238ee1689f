# The ResNet scene branch at demo scale: the ResNet baseline's input size (ResNetBackbone.yaml).
model:
  scene_branch:
    init_args:
      input_size: [64, 112]
