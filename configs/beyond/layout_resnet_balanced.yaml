# Beyond the paper: layout_resnet_drop.yaml with each explanation's loss weighted by its rarity:
# a label's positives weigh (negatives / positives) ** 0.5 in the training split (OIAModule's
# explanation_balance), so that rare explanations are predicted at the metrics' 0.5 threshold
# (chosen on val against 0 and 1, docs/tables.md).
base: layout_resnet_drop.yaml
model:
  explanation_balance: 0.5
