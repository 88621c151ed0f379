# The project's synthetic articulated shapes (gwcnn_repro.data.make_synthetic_dataset), written
# once under $GWCNN_CACHE/synthetic/<layout>_c<classes>_n<per_class>_t<train>: `synthetic.train`
# of `synthetic.per_class` poses per class are training shapes. `synthetic.layout`: shrec
# (<class>/{train,test}/T<id>.obj, index_shrec) or modelnet (<class>/{train,test}/<class>_NNNN.off,
# index_modelnet, with data.fold / data.n_folds).
#   gwcnn-run data=synthetic cell=split10_distorted profile=smoke
#   gwcnn-run data=synthetic data.synthetic.layout=modelnet cell=split10_distorted profile=smoke
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
name: synthetic
dataset: synthetic
root: null
split: "16"
fold: null
n_folds: 5
n_points: ${profile.n_points}
synthetic:
  classes: 3
  per_class: 6
  train: 4
  layout: shrec
