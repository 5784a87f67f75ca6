# Reference x basis width: the four references, each with RBF widths 0.5, 1 (the paper's) and
# 2: 12 jobs, each a nominal run and a small Monte Carlo (how active the NN term gets).
#   quavjax sweep=reference_basis
name: reference_basis
analyses: [nominal, robustness]
mc:
  n_samples: 256
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      reference: helix,hover,step,figure8
      basis.width: 0.5,1.0,2.0
