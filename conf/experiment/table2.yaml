# @package _global_
# Table 2: SHREC'11 split 10: learned metric vs. the distorted grid vs. the plain grid with D4
# augmentation (no learning for the last two). The learned row twice: under the paper's protocol
# (split10_learned_paper: warm starts, the smallest training loss; shared with Table 1) and
# under ours (split10_learned: cold validation maps select D0).
#   gwcnn-run -m experiment=table2 profile=fast
#   gwcnn-run -m experiment=table2 profile=smoke
sweep:
  name: table2
  tables: [2]
hydra:
  sweeper:
    params:
      cell: split10_learned_paper,split10_learned,split10_distorted,split10_augmented
      seed: range(${profile.n_seeds})
