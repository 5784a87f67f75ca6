# shared-step adaptive Dormand-Prince 5(4) (Monte Carlo runs: experiment=robustness): one step
# size per block of samples, error <= rtol (|y| + 1) per state component; dt is the grid the
# metrics are sampled on (states from the 4th-order dense output), not the step.
method: dopri5
rtol: 1.0e-05
group_by: null  # stiffness: blocks of like stiffness (fewer shared steps; answers move within rtol)
dt: 0.01
t_final: 20.0
save_dt: 0.02
compensated: false
