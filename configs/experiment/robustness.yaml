# @package _global_
# Monte Carlo over the paper's uncertain quantities (uncertainty.*): success rates with
# intervals, percentile envelopes of ||e1||(t), histograms, worst samples.
name: robustness
description: a Monte Carlo over the paper's uncertain quantities
analyses: [robustness]
mc:
  n_samples: 4096
