# Oracle objects: the full model, with the objects taken from the box labels instead of the
# detector's detections (ROI features pooled from the same frozen feature maps, class from the
# label, score 1). How far the paper's model gets when detection is perfect. `object_labels` is
# a data root with labels/det_20/det_{split}.json (BDD100K's layout, and `oia data synth`'s).
base: top10.yaml
model:
  backbone:
    init_args:
      objects: labels
      object_labels: data/bdd-oia
