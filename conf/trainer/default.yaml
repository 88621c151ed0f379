# Classifier training with D0 fixed (paper §5: l1 1e-4, l2 1e-5, weight decay 1e-5, 200 epochs).
# The keys are the fields of gwcnn_repro.train.config.TrainerConfig.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
epochs: ${profile.classifier_epochs}
batch_size: 32
lr: 1e-3
l1: 1e-4
l2: 1e-5
weight_decay: 1e-5
# feed all 8 D4 copies of every training image (Table 2's augmented row)
augment_d4: false
# >0: train CNN and D0 end to end for this many epochs after the CNN (the paper found it slow)
finetune_epochs: 0
finetune_lr: 1e-4
