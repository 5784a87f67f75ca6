# Law x model variant: the scalar law (3.15) and the comparison weight-matrix law, each on the
# intermediary plant (as the proof assumes) and the ideal-attitude plant (4.1): 4 jobs, each a
# nominal run and a Monte Carlo over the paper's uncertain quantities.
#   quavjax sweep=law_model
name: law_model
analyses: [nominal, robustness]
mc:
  n_samples: 512
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      law: scalar,matrix
      model: intermediary,ideal_attitude
