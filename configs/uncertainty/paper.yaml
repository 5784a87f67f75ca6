# The paper's uncertain quantities (quavjax.mc.spec.UncertaintySpec): the unknown damping K
# (EQUATIONS.md [choice]: Monte Carlo over [0, 1] kg/s per axis), the mass to +-20 %, and the
# initial position and velocity around the paper's 0.3 and 0.5 per component.
design: sobol
fields:
  K: {kind: uniform, low: 0.0, high: 1.0}
  m: {kind: uniform, low: 0.4, high: 0.6}
  p0: {kind: uniform, low: 0.0, high: 0.6}
  v0: {kind: uniform, low: 0.0, high: 1.0}
