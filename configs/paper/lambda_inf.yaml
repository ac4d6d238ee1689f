# Table 3, lambda = infinity: explanations only (the action loss is switched off). Its action
# head is untrained, so its checkpoint is picked by the explanations' val F1_all (here, for
# `oia fit` alone and the suite alike).
base: top10.yaml
checkpoint_monitor: val/explanation_f1_all
model:
  explanation_weight: 1.0
  action_weight: 0.0
