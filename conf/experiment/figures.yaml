# @package _global_
# The paper's figures 2, 3/4, 7, 8 and 9, one job each (conf/figure/), drawn from the data of
# the cell split10_learned (SHREC'11 split 10/10, GC+CF+WKS, geodesic), seed 0. Each job is a
# kind=figure child run under the parent "figures" (PNGs as artifacts, measured numbers as
# metrics; gwcnn-report's tables skip them); with paths.figures_dir set the PNGs also go there,
# with a README (gwcnn_repro/figures/readme.py).
#   gwcnn-run -m experiment=figures profile=smoke
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=figures profile=fast \
#       paths.figures_dir=reports/figures            (scripts/make_figures.sh)
# Figs. 7-9 take the learned D0 of the split10_learned run of the same settings from the store
# tracking.d0_uri (default tracking.uri; figure.d0=auto); without one they learn it once.
sweep:
  name: figures
  tables: []
hydra:
  sweeper:
    params:
      cell: split10_learned
      figure: fig2,fig3_4,fig7,fig8,fig9
      seed: "0"
