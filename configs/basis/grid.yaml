# a tensor grid: per_axis points on each of the six NN inputs (per_axis**6 centres)
kind: grid
per_axis: 2
low: -9.0
high: 9.0
width: 1.0
