# Table 3, lambda = infinity: explanations only (the action loss is switched off).
base: top10.yaml
model:
  explanation_weight: 1.0
  action_weight: 0.0
