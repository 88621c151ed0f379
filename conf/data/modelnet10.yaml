# ModelNet10, official layout <class>/{train,test}/*.off under $GWCNN_DATA/modelnet10
# (meshes decimated to <= 1000 triangles; see ../shared/data/README.md).
# fold: null evaluates on the official test split; k in [0, n_folds) on the k-th fold of train.
name: modelnet10
dataset: modelnet
root: ${paths.data_dir}/modelnet10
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
