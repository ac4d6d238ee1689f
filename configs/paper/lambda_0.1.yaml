# Table 3: the full model with explanation-loss weight lambda = 0.1.
base: top10.yaml
model:
  explanation_weight: 0.1
