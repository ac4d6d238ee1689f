# Beyond the paper: layout_resnet_drop.yaml whose read-out learns only from the images it
# predicts alone (LayoutOIAHead(scene_logits_residual)): there it is the end-to-end baseline,
# trained as the baseline is, and on the other images the objects and layout learn what they add
# to its logits without pulling them.
base: layout_resnet_drop.yaml
model:
  head:
    init_args:
      scene_logits_residual: true
