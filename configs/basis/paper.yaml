# The paper's basis [choice]: 16 centres c_i * ones(6), c_i evenly spaced in [-9, 9], width 1 (2.6)
kind: diagonal
count: 16
low: -9.0
high: 9.0
width: 1.0
