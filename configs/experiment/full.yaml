# @package _global_
# Everything in one report: the paper reproduction, a Monte Carlo, the bound checks, the
# gain-condition map and the claim checks (a few minutes on 2 cores).
name: full
description: the paper reproduced, its robustness, Theorem 1 and its gain conditions checked, its claims measured
analyses: [paper, robustness, bound_check, gain_conditions, claims]
mc:
  n_samples: 1024
