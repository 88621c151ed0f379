# Fig. 8: tSNE of the mapped descriptors at the fixed grid and at the learned D0, first 10
# SHREC'11 classes (gwcnn_repro/figures/fig8.py). The paper's third panel (geometry images) is
# not part of this project.
#   GWCNN_DATA=../shared/data gwcnn-run figure=fig8 profile=fast paths.figures_dir=reports/figures
#   gwcnn-run figure=fig8 profile=smoke
name: fig8
version: 1
d0: auto              # see conf/figure/fig7.yaml
learn_epochs: null
# SHREC'11's first 10 classes in its label file's order
classes: [alien, ants, armadillo, bird1, bird2, camel, cat, centaur, two_balls, dinosaur]
n_classes: 10
seed: 0               # the tSNE's
