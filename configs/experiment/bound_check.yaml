# @package _global_
# Theorem 1 held against simulation on the paper's case: a, c, c/a, the envelope (3.27),
# for each Psi choice (zero, regularised fit, c-minimising).
name: bound_check
description: Theorem 1's bound c/a and envelope (3.27) checked along the run
analyses: [bound_check]
# The largest L2/envelope after t = 0 sits at the first step (the ratio starts at 1 and falls):
# its value depends on dt, so check at the paper reproduction's dt.
integrator:
  dt: 0.001
