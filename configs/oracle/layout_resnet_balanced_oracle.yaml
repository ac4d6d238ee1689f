# Oracle objects for the ResNet scene branch model with its explanations weighted by their rarity:
# beyond/layout_resnet_balanced.yaml with the objects from the box labels (see top10_oracle.yaml).
base: ../beyond/layout_resnet_balanced.yaml
model:
  backbone:
    init_args:
      objects: labels
