# Fig. 9: features of the first and the last conv layer of a classifier trained at the learned
# D0, mapped back to the shapes through Γᵀ, as the distance from a point p to all points of the
# same shape, of another shape of its class and of a shape of another class
# (gwcnn_repro/figures/fig9.py). Paper: two kinds of bird.
#   GWCNN_DATA=../shared/data gwcnn-run figure=fig9 profile=fast paths.figures_dir=reports/figures
#   gwcnn-run figure=fig9 profile=smoke
name: fig9
version: 1
d0: auto              # see conf/figure/fig7.yaml
learn_epochs: null
classes: [bird1, bird2]
point: 0              # p: A's most eccentric extremity (a wing tip)
n_marked: 5
epochs: null          # classifier epochs; null: the cell's trainer.epochs
up: pca
