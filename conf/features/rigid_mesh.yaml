# Descriptors (paper §3.2's extrinsic set for polygon soups, ModelNet10 meshes only): the §5
# rigid set of features/rigid.yaml (dhist, pca, height; its parameters are documented there)
# plus two that need faces, so point clouds (ModelNet40's .npy) refuse this set:
#   sdf (1 channel): shape diameter function (Shapira et al. 2008, pymeshlab) per vertex,
#     divided by the bounding-box diagonal; 1 where no ray hits the surface again.
#   abscurv (1 channel): log1p of |k1| + |k2| (Meyer et al. 2003 operators) x the bounding-box
#     diagonal; the log keeps the few crease vertices from dominating the z-scoring.
# `prepare` is what every shape's preprocessing computes; `use` is this cell's channels.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
prepare: [dhist, pca, height, sdf, abscurv]
use: [dhist, pca, height, sdf, abscurv]
# FeatureNormalizer clip mode, fitted on the training split: quantile | rank | none.
normalize: quantile
