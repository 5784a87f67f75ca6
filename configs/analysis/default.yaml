# Options of each analysis, passed as keyword arguments to its producer, or to its report
# section when that is the one taking them (see quavjax/app/experiments.py); an option
# neither takes is refused before anything runs. Add others with +analysis.NAME.KEY=VALUE.
paper:                 # the reproduction runs at the paper's accuracy whatever integrator.dt is
  dt: 0.001            # [s] RK4 step (integrator.dt stays the Monte Carlo's)
  save_every: 1        # every step saved: closest approach, Uz <= 0 time measured at dt resolution
  compensated: true    # Kahan-compensated update (float32 roundoff 5e-6 m instead of 5e-5 m)
nominal: {}
robustness:
  tol: 0.05            # [m] tracking tolerance on max ||e1|| after the settling time
  level: 0.95          # confidence level of the Clopper-Pearson intervals
  n_worst: 8           # worst samples listed with their parameters
bound_check: {}
gain_conditions: {}
claims: {}
