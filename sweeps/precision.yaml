# float32 x float64 agreement: the paper reproduction and the same Monte Carlo (same seed) in
# both precisions; the comparison table's "spread" row is the relative disagreement.
#   quavjax sweep=precision
name: precision
analyses: [paper, robustness]
mc:
  n_samples: 512
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      precision: float32,float64
