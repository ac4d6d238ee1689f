# The end-to-end baseline (paper/baseline_resnet101.yaml) with the explanation weighting of
# layout_resnet_balanced.yaml, so that the object-induced row is compared with a baseline
# trained the same way.
base: ../paper/baseline_resnet101.yaml
model:
  explanation_balance: 0.5
