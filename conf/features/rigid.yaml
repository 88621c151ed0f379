# Descriptors (paper §5, ModelNet): distance histogram, local PCA, height, as in [KHS10]
# (Kalogerakis et al. 2010) through [KCGF14] (Kim et al. 2014); points only, so this set also
# runs on ModelNet40's .npy point clouds. Parameters (gwcnn_repro/geometry/extrinsic.py):
#   dhist (5 channels): per sample, the mu-weighted histogram of its Euclidean distances to all
#     samples, divided by the shape's largest, in DHIST_BINS = 5 equal bins over [0, 1].
#   pca (3 channels): eigenvalues l1 >= l2 >= l3 of the covariance of the PCA_NEIGHBORS = 30
#     nearest dense points (a mesh's 10 N surface samples; a cloud's input points), as
#     linearity (l1 - l2) / l1, planarity (l2 - l3) / l1, scattering l3 / l1 (one scale;
#     KHS10 use several).
#   height (1 channel): the coordinate on HEIGHT_AXIS = 2 (z: ModelNet is z-up), rescaled to
#     [0, 1] over the shape's samples.
# `prepare` is what every shape's preprocessing computes; `use` is this cell's channels.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
prepare: [dhist, pca, height]
use: [dhist, pca, height]
# FeatureNormalizer clip mode, fitted on the training split: quantile | rank | none.
normalize: quantile
