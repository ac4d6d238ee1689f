"""The scores: F1, thresholds, calibration, grounding, faithfulness, counterfactuals, conditions."""
