# fixed-step RK4 over the paper's 20 s horizon; dt = 5e-3 s is within ~1e-5 m of a tight solve
# on the paper's case (use integrator=rk4_fine for 1e-3 s, the golden-tested step)
method: rk4
dt: 0.005
t_final: 20.0
save_dt: 0.02
compensated: false
