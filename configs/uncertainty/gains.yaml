# the issue's benchmark box: kappa1 in [1, 30], kappa2 in [2, 20], K in [0, 1]^3, random initial conditions
design: sobol
fields:
  kappa1: {kind: uniform, low: 1.0, high: 30.0}
  kappa2: {kind: uniform, low: 2.0, high: 20.0}
  K: {kind: uniform, low: 0.0, high: 1.0}
  p0: {kind: uniform, low: -1.0, high: 1.0}
  v0: {kind: uniform, low: -1.0, high: 1.0}
