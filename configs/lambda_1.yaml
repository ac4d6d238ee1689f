# Table 3: the full model with explanation-loss weight lambda = 1.
base: top10.yaml
model:
  explanation_weight: 1.0
