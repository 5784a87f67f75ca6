# @package _global_
# kappa1, kappa2 sampled across and below the theorem's sufficient region (kappa1 > 1/2, kappa2 > 1)
name: gain_conditions
description: where the gain conditions kappa1 > 1/2, kappa2 > 1 are needed, and where not
analyses: [gain_conditions]
mc:
  n_samples: 2048
