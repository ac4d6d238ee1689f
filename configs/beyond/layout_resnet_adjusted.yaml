# Beyond the paper: layout_resnet_drop.yaml, trained the same way, its explanations decided by
# post-hoc logit adjustment: each is predicted when logit + 0.75 log(negatives / positives) > 0, the
# odds counted in the training split (OIAModule's explanation_adjustment), that is when its
# probability is above 1 / (1 + odds ** 0.75), between 0.5 and its training-split rate. The loss, the
# actions and the checkpoint chosen are the drop-path row's. 0.75 chosen on val against 0 to 2, on the
# drop-path row's checkpoints (docs/tables.md, "Explanations decided by their training odds").
base: layout_resnet_drop.yaml
model:
  explanation_adjustment: 0.75
