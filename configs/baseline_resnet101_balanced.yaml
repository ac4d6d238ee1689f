# The end-to-end baseline (baseline_resnet101.yaml) with the explanation weighting of
# top10_layout_resnet_balanced.yaml, so that the object-induced row is compared with a baseline
# trained the same way.
base: baseline_resnet101.yaml
model:
  explanation_balance: 0.5
