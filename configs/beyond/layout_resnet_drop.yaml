# Beyond the paper: layout_resnet.yaml with drop-path on the head: in training, half the
# images are predicted by the scene's direct read-out alone (LayoutOIAHead(scene_logits_only)),
# so that the ResNet branch learns to predict by itself and is not left to the frozen features.
base: layout_resnet.yaml
model:
  head:
    init_args:
      scene_logits_only: 0.5
