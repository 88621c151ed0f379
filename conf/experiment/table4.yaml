# @package _global_
# Table 4: ModelNet10 and ModelNet40, one run per cross-validation fold (§5: "5-fold cross
# validation during training"): fold k learns D0 and trains the CNN on the other folds of the
# official train split, selects the classifier's epoch on fold k, and is scored on the official
# test split; the report gives the mean ± std over the folds. Under SLURM each fold is one job:
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=table4 profile=fast hydra/launcher=slurm
#   gwcnn-run -m experiment=table4 profile=smoke        (synthetic stand-ins, 2 folds)
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=table4 profile=fast   (2 CPU cores: the
#     per-class subsets and n = 256 of conf/profile/fast.yaml)
sweep:
  name: table4
  tables: [4]
hydra:
  sweeper:
    params:
      cell: modelnet10,modelnet10_baseline,modelnet40,modelnet40_baseline
      data.fold: range(${profile.n_folds_modelnet})
      seed: range(1)
