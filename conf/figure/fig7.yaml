# Fig. 7: one descriptor's images before (distorted grid) and after metric learning, for 2
# classes x 3 meshes (gwcnn_repro/figures/fig7.py).
#   GWCNN_DATA=../shared/data gwcnn-run figure=fig7 profile=fast paths.figures_dir=reports/figures
#   gwcnn-run figure=fig7 profile=smoke
# figure.d0: auto (the learned D0 of this cell's table run in the store tracking.d0_uri, default
# tracking.uri; else learn it here), learn, grid, runs:/<run id>/model/learned_D0.pt or a file
# (gwcnn_repro/cli/figure_job.py).
name: fig7
version: 1
d0: auto
learn_epochs: null    # null: the cell's metric_learning.epochs
classes: [man, horse]
channel: wks
n_meshes: 3
split: test           # shapes metric learning never saw
up: pca
