# Entropic GW (Solomon et al. 2016, Alg. 1) as the paper runs it: alpha = 0.005, 50 cold outer
# iterations for a shape's first map, 5 warm-started ones inside the Siamese stage (§3.2).
# The keys are the fields of gwcnn_repro.gw.GWSettings, whose docstring says what each does; the
# ones not written here take GWSettings' defaults (the only place a solver default is written):
# n_iter_grad, eta, sinkhorn_tol, sinkhorn_max_iter, store_dtype, d_rank, d_rank_tol, d0_rank.
#   gwcnn-run solver.alpha=0.01 ...   solver.d_rank=auto ...   solver.sinkhorn_tol=1e-7 ...
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
alpha: ${profile.alpha}
n_iter_cold: ${profile.n_iter_cold}
n_iter_warm: ${profile.n_iter_warm}
# dense (null) or factored (auto / a rank) metrics in the GW products: the profile's choice
d_rank: ${profile.d_rank}
d0_rank: ${profile.d0_rank}
