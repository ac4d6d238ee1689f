# Oracle objects for the ResNet scene branch model: beyond/layout_resnet_drop.yaml with the objects
# from the box labels (see top10_oracle.yaml). How much its objects and layout add to the read-out
# when detection is perfect: the detector's share of what they do not add.
base: ../beyond/layout_resnet_drop.yaml
model:
  backbone:
    init_args:
      objects: labels
