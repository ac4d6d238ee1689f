# Table 4 "top-5": the full model keeping the 5 best-scored objects.
base: top10.yaml
model:
  selector:
    init_args:
      k: 5
