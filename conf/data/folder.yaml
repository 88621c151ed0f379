# Your own shapes: any tree <class>/**/*.{obj,off,ply} under data.root (gwcnn_repro.data.index_folder).
# The class is the top-level sub-folder's name; mesh files in nested folders (<class>/train/x.off)
# count too. Each class draws round(train_fraction x n) train shapes (at least 1, at most n - 1),
# seeded by `seed`, from its files in sorted path order; the rest is the test set. A class with
# fewer than 2 meshes stops the run before any work; a bad mesh is skipped and recorded.
#   gwcnn-run data=folder data.root=DIR profile=fast                       # one configuration
#   gwcnn-run data=folder data.root=DIR data.train_fraction=0.7 cell=split10_distorted profile=fast
#   gwcnn-run -m data=folder data.root=DIR cell=split10_learned,split10_distorted seed=0,1,2
#   gwcnn-run data=folder data.root=DIR profile=smoke data.dataset=folder  # a quick check
# (profile=smoke swaps every data option for the synthetic shapes unless data.dataset=folder is
# given after it, as above.) The cell's data.split does not apply here.
# The run hash covers data.name, not data.root: the default name includes the root, so two
# folders are two runs; set data.name=NAME to keep the runs when the folder moves.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
name: folder:${data.root}
dataset: folder
root: ???
train_fraction: 0.5
split: "16"
fold: null
n_folds: 5
n_points: ${profile.n_points}
# Used only when dataset is "synthetic" (profile=smoke without data.dataset=folder).
synthetic:
  classes: 3
  per_class: 6
  train: 4
  layout: shrec
