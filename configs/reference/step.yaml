# smoothed step from start to end at t_step, tanh blend of time scale tau [s]
kind: step
start: [0.0, 0.0, 1.0]
end: [1.0, 1.0, 2.0]
t_step: 1.0
tau: 0.2
