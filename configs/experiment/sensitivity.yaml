# @package _global_
# Sensitivity (quavjax.analysis.sensitivity.run_sensitivity): first-order and total Sobol
# indices (Saltelli design on scrambled Sobol points, intervals across independent
# scrambles) over the uncertainty box, and local elasticities d log f / d log p at the
# nominal point from one reverse-mode gradient.
name: sensitivity
description: which uncertain quantity drives the error (Sobol indices, local gradients)
analyses: [sensitivity]
integrator:
  dt: 0.01
  t_final: 5.0
  save_dt: 0.01
analysis:
  sensitivity:
    metric: ultimate_e1
    box:
      K: [0.0, 1.0]
      m: [0.4, 0.6]
      wind: [-1.0, 1.0]
      v0: [0.0, 1.0]
    n: 256                       # rows of A and B: n (groups + 2) runs
    seed: 0
    n_boot: 200                  # resamples, only for interval=bootstrap (replicates=1)
    conf: 0.95
    per_axis: false              # true: one factor per axis of a vector field
