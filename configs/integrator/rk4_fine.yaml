method: rk4
dt: 0.001
t_final: 20.0
save_dt: 0.02
compensated: false
