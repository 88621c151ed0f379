# Table 3 ablation: the GC channel only (same preprocessing as gc_cf_wks).
# `prepare` is what every shape's preprocessing computes: always all three, so every feature
# ablation of Table 3 shares one preprocessing cache. `use` is this cell's channels.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
prepare: [gc, cf, wks]
use: [gc]
# FeatureNormalizer clip mode, fitted on the training split: quantile | rank | none.
normalize: quantile
