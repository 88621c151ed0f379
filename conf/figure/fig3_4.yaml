# Figs. 3 and 4: the toy experiment of §3.1: learn D0 so that a descriptor of two shapes of
# different classes maps consistently (gwcnn_repro/toy.py), and map an indicator of one region
# through the initial and the learned D0 (gwcnn_repro/figures/fig3_4.py). Reports the
# consistency loss before and after. Paper: a one- and a two-headed bunny; here centaur vs horse.
#   GWCNN_DATA=../shared/data gwcnn-run figure=fig3_4 profile=fast paths.figures_dir=reports/figures
#   gwcnn-run figure=fig3_4 profile=smoke
name: fig3_4
version: 1
classes_a: [centaur, biped]
classes_b: [horse, quadruped]
feature: wks
steps: 20             # Adam steps (the n = 1000 report used 40; ~0.75 s/step at n = 500)
lr: 0.05
cold_every: 5         # the kept D0 is the one with the smallest loss on cold solves
n_marked: 5
region_point: 0       # the indicator surrounds A's most eccentric extremity
region_radius: 0.2    # of A's geodesic diameter
up: pca
