# Oracle objects: the full model, with the objects taken from the box labels instead of the
# detector's detections (ROI features pooled from the same frozen feature maps, class from the
# label, score 1). How far the paper's model gets when detection is perfect. The boxes come from the
# run's data root (labels/det_20/det_{split}.json: BDD100K's layout, and `oia data synth`'s);
# `--model.backbone.init_args.object_labels DIR_OR_FILE` takes them from elsewhere.
base: ../paper/top10.yaml
model:
  backbone:
    init_args:
      objects: labels
