# Beyond the paper: layout_resnet_residual.yaml with each explanation's loss weighted by its
# rarity in the training split, as layout_resnet_balanced.yaml weighs them.
base: layout_resnet_residual.yaml
model:
  explanation_balance: 0.5
