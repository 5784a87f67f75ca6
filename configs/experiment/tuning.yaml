# @package _global_
# Gain tuning (quavjax.analysis.tuning.run_tuning): kappa1, kappa2, gamma, beta in log space
# with optax over a vmapped training batch from the uncertainty box; judged against the
# paper's gains on a held-out Monte Carlo set drawn from a different seed.
name: tuning
description: tune the gains for an expected (or soft worst-case) cost, judged on a held-out set
analyses: [tuning]
integrator:
  dt: 0.01
  t_final: 5.0
  save_dt: 0.01
analysis:
  tuning:
    gains: [kappa1, kappa2, gamma, beta]
    objective: mean              # mean | softmax (temperature below)
    temperature: 0.1
    box:
      K: [0.0, 1.0]
      m: [0.4, 0.6]
      p0: [0.0, 0.6]
      v0: [0.0, 1.0]
    n_train: 32
    n_test: 256
    seed: 0
    test_seed: 1
    n_iters: 60
    lr: 0.05
    thrust_limit: 20.0           # [N] penalty threshold (4x hover thrust at m = 0.5 kg)
    tilt_limit: 1.0              # [rad]
    weights: {w_rms: 1.0, w_ultimate: 1.0, w_effort: 0.01, w_thrust: 10.0, w_tilt: 10.0}
