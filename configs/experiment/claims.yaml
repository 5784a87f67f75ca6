# @package _global_
# The paper's claims measured: cost per step (scalar vs matrix law as the neuron count grows),
# the adaptive parameter's amplitude, how active the NN term is.
name: claims
description: the paper's claims about its scalar adaptive law, measured
analyses: [claims]
mc:
  n_samples: 256
