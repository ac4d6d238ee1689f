# Beyond the paper: top10_layout_resnet_drop.yaml, trained the same way, its explanations decided by
# post-hoc logit adjustment: each is predicted when logit + log((negatives / positives) ** 1.0) > 0,
# the odds counted in the training split (OIAModule's explanation_adjustment), so that a label is
# predicted when its probability is above its training-split rate. The loss, the actions and the
# checkpoint chosen are the drop-path row's. 1.0 chosen on val (docs/tables.md).
base: top10_layout_resnet_drop.yaml
model:
  explanation_adjustment: 1.0
