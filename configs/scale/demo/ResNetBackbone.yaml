# Demo scale, the end-to-end ResNet baseline: a ResNet-18 from scratch (no ImageNet weights
# offline) on the frame shrunk as the paper shrinks 720x1280 to 224 (about 0.3x): 224x384 -> 64x112.
model:
  backbone:
    init_args:
      architecture: resnet18
      weights: null
      input_size: [64, 112]
