"""The tables ``oia report`` adds to the paper's: which test metric each column shows, and the note
printed under each (grounding and calibration, objects removed, counterfactual scenes)."""

from __future__ import annotations

#: The grounding and calibration table (not in the paper): (column, test metric).
GROUNDING_COLUMNS = (
    ("hit@1", "test/grounding_hit1"),
    ("hit@3", "test/grounding_hit3"),
    ("random hit@1", "test/grounding_hit1_random"),
    ("detector-score hit@1", "test/grounding_hit1_score"),
    ("deletion top", "test/grounding_deletion_top"),
    ("deletion random", "test/grounding_deletion_random"),
    ("scored", "test/grounding_count"),
    ("ECE", "test/ece_all"),
    ("ECE val T", "test_calibrated/ece_all"),
    ("cell hit@1", "test/grounding_cell_hit1"),
    ("cell random", "test/grounding_cell_hit1_random"),
    ("every true: hit@1", "test/grounding_all_hit1"),
    ("per label", "test/grounding_all_hit1_label_mean"),
    ("random", "test/grounding_all_hit1_random"),
    ("pointing", "test/grounding_all_point1"),
    ("pointing per label", "test/grounding_all_point1_label_mean"),
    ("pointing random", "test/grounding_all_point1_random"),
    ("scored all", "test/grounding_all_count"),
    ("deletion AUC: evidence", "test/grounding_deletion_auc_evidence"),
    ("detector order", "test/grounding_deletion_auc_score"),
    ("random order", "test/grounding_deletion_auc_random"),
)


#: The objects-removed table (oia_lightning.evaluation.faithfulness): (column, test metric).
OBJECTS_REMOVED_COLUMNS = (
    ("objects kept", "test/objects_kept"),
    ("object-caused mF1", "test/object_explanation_mf1"),
    ("without objects", "test/objects_removed/object_explanation_mf1"),
    ("object-caused predicted", "test/object_explanation_rate"),
    ("predicted without objects", "test/objects_removed/object_explanation_rate"),
    ("explanation mF1 without objects", "test/objects_removed/explanation_mf1"),
    ("action mF1 without objects", "test/objects_removed/action_mf1"),
)

OBJECTS_REMOVED_NOTE = (
    "The test split again with every object the backbone gave the model removed (none to select; the "
    "scene map as it was). *object-caused mF1*: the mean F1 of the 14 explanations that objects cause (a car "
    "or a person in the way, the lights, a sign, obstacles on a side lane, the car ahead), as the model sees "
    "the frame and *without objects*; *object-caused predicted*: the share of (frame, such explanation) pairs "
    "predicted on. A model induced by its objects loses them without its objects; a row without objects "
    "(*objects kept* 0) loses nothing."
)


#: The counterfactual-scenes table (oia_lightning.evaluation.counterfactual): (column, test metric).
COUNTERFACTUAL_COLUMNS = (
    ("flip accuracy", "test/counterfactual/flip_accuracy"),
    ("stability", "test/counterfactual/stability"),
    ("action flip", "test/counterfactual/action_flip_accuracy"),
    ("explanation flip", "test/counterfactual/explanation_flip_accuracy"),
    ("remove cause", "test/counterfactual/remove_cause/flip_accuracy"),
    ("switch light", "test/counterfactual/switch_light/flip_accuracy"),
    ("move front car", "test/counterfactual/move_front_car/flip_accuracy"),
    ("remove bystander: stability", "test/counterfactual/remove_bystander/stability"),
    ("scored pairs", "test/counterfactual/pairs"),
)

COUNTERFACTUAL_NOTE = (
    "Each test scene against its edited copies (`oia data synth`: the object causing an explanation removed, "
    "a light's colour switched, the car in front moved to a side lane, an object that causes nothing removed; "
    "re-rendered and relabelled by the same rules). *flip accuracy*: of the labels (4 actions, 21 explanations) "
    "an edit changes, the share whose prediction follows to the new label (right before and after); "
    "*stability*: of the labels it leaves, the share whose prediction stays. Per kind: that kind's flip accuracy "
    "(a bystander changes no label: its stability). Defined in `docs/explanations.md`."
)


GROUNDING_NOTE = (
    "Over the test explanations that are on, predicted, and have a cause box (the synthetic scenes' "
    "`labels/causes/`; *scored*: how many, mean over seeds). *hit@1* / *hit@3*: the kept object whose removal "
    "lowers the explanation's logit most (any of the three most) overlaps a cause box (IoU >= 0.5), the "
    "pointing game (Zhang et al., ECCV 2016) on objects; *random hit@1*: a kept object drawn at random; "
    "*detector-score hit@1*: the kept object the detector scores highest. *deletion top* / *random*: the "
    "explanation's probability drop when its top evidence object (a random kept object) is removed, the "
    "deletion metric of RISE (Petsiuk et al., BMVC 2018). *ECE*: expected calibration error of all 25 labels' "
    "probabilities (15 bins); *ECE val T*: after a temperature per kind fitted on val. *cell hit@1*: over the "
    "explanations with any cause in the frame (a box, or a lane marking's curve), the 7x7 scene cell whose "
    "occlusion lowers the logit most holds part of a cause; *cell random*: the share of cells that do. "
    "*every true*: the same set for every model, each explanation that is on and has a cause box, predicted or "
    "not (*scored all*; no kept object is a miss): *hit@1* as above, *per label* its mean over the explanations "
    "(each label weighs the same), *random* for a random kept object; *pointing*: the top evidence box's centre "
    "within 15 px of a cause box (the pointing game as TorchRay implements it). *deletion AUC*: on that set, "
    "the kept objects removed one by one (up to 5) in the order of the model's evidence, the detector's scores "
    "(*detector order*) or at random, the mean of the deciding probability over the removals 0-5 (lower: the "
    "order finds what the explanation rests on sooner). Rows "
    "without object slots have no object grounding, rows without a global module no cell grounding (–)."
)


CONDITIONS_NOTE = (
    "The test frames by the conditions their BDD100K detection labels record (`weather`, `scene`, `timeofday`; "
    "`oia_lightning.evaluation.conditions`): each value's action and explanation mF1 over its frames. A frame without "
    "attributes is counted apart (`test/condition/unlabelled_frames`), never guessed."
)
