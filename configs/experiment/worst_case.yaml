# @package _global_
# Worst-case search (quavjax.analysis.worstcase.run_worst_case): projected gradient ascent
# with optax from many vmapped starts over a box of uncertain parameters, with a fall-back
# to the cross-entropy method when gradients are unreliable, against pure Monte Carlo at the
# same budget. Short horizon and coarse step: the search runs thousands of closed loops.
name: worst_case
description: gradient-based worst-case search over the uncertainty box, against Monte Carlo at equal budget
analyses: [worst_case]
integrator:
  dt: 0.01
  t_final: 5.0
  save_dt: 0.01
analysis:
  worst_case:
    metric: ultimate_e1          # ultimate_e1 | max_L2_over_envelope | max_thrust | rms_e1 | max_e1 | effort | max_tilt | cost
    box:                         # {field: [low, high]} (vector fields: all axes, or "K[2]": [low, high])
      K: [0.0, 1.0]
      m: [0.4, 0.6]
      wind: [-1.0, 1.0]
    n_starts: 16
    n_iters: 30
    seed: 0
    method: auto                 # auto (gradient, CEM fall-back) | gradient | cem
    lr: 0.05
    grad_cost_runs: 16.0         # runs charged for one forward+backward pass, or "measured" (timed here)
