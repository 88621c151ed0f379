# ModelNet40 as 1024-point clouds, <class>/{train,test}/*.npy under $GWCNN_DATA/modelnet40_points.
# NEEDS ISSUE 10: run_cell reads ModelNet meshes (.off) only; point-cloud input is issue 10's.
# Until then only the smoke profile (synthetic data) runs a cell with this data option.
name: modelnet40
dataset: modelnet
root: ${paths.data_dir}/modelnet40_points
split: official
fold: null
n_folds: 5
n_points: ${profile.n_points}
# Used only when dataset is "synthetic" (the smoke profile): the synthetic shapes in ModelNet's
# layout (<class>/{train,test}/<class>_NNNN.off, some with the fused "OFF<V> <F> 0" header),
# indexed by index_modelnet like the real data, folds included. A fold's retrieval mAP needs 2
# held-out shapes per class: data.fold=0 data.n_folds=2 on this set (4 train shapes per class).
synthetic:
  classes: 3
  per_class: 6
  train: 4
  layout: modelnet
