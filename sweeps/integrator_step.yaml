# Integrator step: the paper reproduction at dt = 10, 5, 2.5 and 1 ms (float64), to see where
# the headline numbers stop moving.
#   quavjax sweep=integrator_step
name: integrator_step
analyses: [paper]
precision: float64
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      integrator.dt: 0.01,0.005,0.0025,0.001
