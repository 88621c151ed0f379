# The paper-size campaign of issue 18: Tables 1-4 at profile=paper, in groups, each a list of
# sweeps (cells x seeds x folds). The one source of what it runs and in which order:
#   - scripts/paper_runs.sh runs these sweeps, group by group, sweep by sweep;
#   - gwcnn-report --progress FILE reads them to say what is done, running and left, and how long
#     the rest should take at the pace the store's runs have measured.
# A sweep marked `optional: true` runs in its place like any other; the campaign is complete
# without it. Each (cell, seed, fold) runs once: a rerun skips the FINISHED ones and resumes the
# stopped ones from their checkpoints, so the sweeps may be regrouped between sessions without
# losing work.
profile: paper
# Jobs at a time: scripts/paper_runs.sh starts this many lanes, each going through the whole
# plan in order with one job at a time; a job another lane is running is skipped (its claim),
# so the lanes act as one queue and no core waits at the end of a sweep or of a group.
parallel: 2
# A dataset whose runs have not measured a unit yet (gwcnn-report --progress) is priced by its
# kin's runs, then by the whole plan's: ModelNet40's clouds cost what ModelNet10's meshes do per
# shape at n = 1000 (gwcnn-bench modelnet, reports/modelnet_benchmark_mn{40,10}_n1000.md: warm
# GW 0.505 / 0.501 s, cold 0.99 / 1.10 s, maps 0.64 / 0.74 s), and SHREC'11's (most of the
# plan's runs) are about 30 % cheaper
price_like: {modelnet40: modelnet10}
groups:
  1:  # Tables 1 and 2 on SHREC'11: 3 seeds for split 10's learned (paper), distorted and baseline
      # (issue 18), and for the D4-augmented grid too (12 min a seed), so that both links of
      # claim 1 (learned > distorted > D4) are paired over the same 3 split draws
    - {name: g1_cheap, cells: [split10_baseline, split10_distorted], seeds: [0, 1, 2]}
    - {name: g1_cheap1, cells: [split16_baseline, split10_augmented], seeds: [0]}
    # the learned cells whose runs were under way when the first store was lost (never
    # finished), before those that finished there (reports/paper_first_store/) are redone
    - {name: g1_cold, cells: [split10_learned], seeds: [0]}
    - {name: g1_seeds, cells: [split10_learned_paper], seeds: [1, 2]}
    - {name: g1_learned, cells: [split10_learned_paper, split16_learned], seeds: [0]}
    - {name: g1_d4_seeds, cells: [split10_augmented], seeds: [1, 2]}
  2:  # Table 4, ModelNet10: the full official split that $GWCNN_DATA has, 5 folds, + no-map;
      # fold 0 of both cells first, so the table has a row of each before the other folds
    - {name: g2_mn10, cells: [modelnet10_baseline, modelnet10], seeds: [0], folds: [0]}
    - {name: g2_mn10_folds, cells: [modelnet10_baseline, modelnet10], seeds: [0],
       folds: [1, 2, 3, 4]}
  3:  # Table 3 on SHREC'11 (GC+CF+WKS geodesic is split10_learned_paper, in group 1)
    - {name: g3_t3, cells: [split10_euclidean, split10_gc_cf, split10_gc], seeds: [0]}
  4:  # Table 4, ModelNet40: the full official split, as many folds as fit (fold 0 first), + no-map;
      # folds 1-4 are optional (issue 18: "as many folds as fit, at least one"; ~26 h a fold on
      # 2 cores): the lanes run them last, and the progress page gives the campaign's time
      # without them too
    - {name: g4_mn40, cells: [modelnet40_baseline, modelnet40], seeds: [0], folds: [0]}
    - {name: g4_mn40_folds, cells: [modelnet40_baseline, modelnet40], seeds: [0],
       folds: [1, 2, 3, 4], optional: true}
