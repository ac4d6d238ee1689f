# Beyond the paper: top10_layout_resnet_residual.yaml with each explanation's loss weighted by its
# rarity in the training split, as top10_layout_resnet_balanced.yaml weighs them.
base: top10_layout_resnet_residual.yaml
model:
  explanation_balance: 0.5
