# The full cascaded quadrotor: rigid-body attitude dynamics with the appendix's adaptive NN
# attitude loop (5.1)-(5.8), command filter, rotor mixing (2.4) with limits, optional motor lag.
# Its gains and constants are params.* (kappa3, kappa4, gamma_a, beta_a, inertia, rotor_b, ...).
name: full
