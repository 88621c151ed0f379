# Fig. 2: the GW fuzzy map of two nearly isometric shapes of one class onto the distorted grid,
# with colour-coded extremities and each one's distribution on the grid (gwcnn_repro/figures/fig2.py).
# Paper: two FAUST humans; here SHREC'11 'man' (the data is that of the cell, split10_learned).
#   GWCNN_DATA=../shared/data gwcnn-run figure=fig2 profile=fast paths.figures_dir=reports/figures
#   gwcnn-run figure=fig2 profile=smoke
name: fig2
version: 1            # bump when the drawing changes: a FINISHED run of the same settings is skipped
classes: [man, woman, biped]   # the first the dataset has (biped: the synthetic smoke set)
n_marked: 5
shapes: []            # [] = the most nearly isometric pair among the first `pool` training shapes
pool: 6
up: pca
