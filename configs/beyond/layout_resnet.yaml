# Beyond the paper: the scene-layout model with an end-to-end image network beside the frozen
# detector: a ResNet-18 (random initial weights) on each frame reduced, trained with the OIA loss,
# its 7x7 map beside the global module's, and the head's direct read-out of the scene's channel
# means added to every logit (LayoutOIAHead(scene_logits=true)), so the ResNet baseline's own path
# is part of the model and the objects add to it.
base: layout_scene_branch.yaml
model:
  scene_branch:
    class_path: oia_lightning.models.scene_branch.ResNetSceneBranch
    init_args:
      architecture: resnet18
      out_channels: 256
  head:
    init_args:
      scene_logits: true
