# Table 6 "single action": the full model with a 4-way softmax action head trained with
# cross-entropy on one action per image. The paper took that action from BDD100K's IMU data,
# which the release lacks: pass a label file {file_name: action} with
#   --data.single_action_labels FILE
# or, without one, the action is derived from the labels (oia_lightning.labels.single_action).
# Its prediction (the argmax, one action) is scored against the multi-label test truth.
base: top10.yaml
model:
  action_loss: softmax
