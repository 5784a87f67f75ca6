# @package _global_
# The default: the paper's Section 4 case (both laws, Figures 2-7) plus a small Monte Carlo
# over the paper's uncertain quantities (uncertainty=paper). Under a minute on 2 cores.
name: paper
description: the paper's case reproduced, with a small Monte Carlo around it
analyses: [paper, robustness]
mc:
  n_samples: 1024
