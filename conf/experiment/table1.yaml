# @package _global_
# Table 1: SHREC'11 classification / retrieval, GWCNN on split 16 / 4 and split 10 / 10, and
# our no-map baseline (histograms + logistic regression) on both splits as extra rows.
#   gwcnn-run -m experiment=table1 profile=fast          (real SHREC'11 under $GWCNN_DATA)
#   gwcnn-run -m experiment=table1 profile=smoke         (synthetic, seconds)
# Seeds: 0 … profile.n_seeds - 1 (override with profile.n_seeds=5; seeds are 0 … n_seeds - 1).
# Both GWCNN rows learn D0 under the paper's protocol (metric_learning.protocol=paper), as the
# paper does; the split-10 cell (split10_learned_paper) is shared with Table 2.
sweep:
  name: table1
  tables: [1]
hydra:
  sweeper:
    params:
      cell: split16_learned,split10_learned_paper,split16_baseline,split10_baseline
      seed: range(${profile.n_seeds})
