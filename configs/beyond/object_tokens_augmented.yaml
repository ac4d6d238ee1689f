# Beyond the paper: the object-token model (object_tokens.yaml) trained for robustness. Half the
# training frames get one of `oia test --corruptions`' image corruptions, a kind and a severity
# drawn at random, on the frame before the detector (data.corruption_augment;
# oia_lightning/data/corruptions.py, docs/robustness.md). The detector then runs on every training
# frame (a feature cache serves only val and test), and the row has seen the kinds it is tested on.
base: object_tokens.yaml
data:
  corruption_augment: 0.5
