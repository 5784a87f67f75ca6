"""Per-sample status codes of a run: one definition for the kernel's two solvers (fixed-step
RK4, shared-step dopri5) and the tables that name them (results, report)."""

STATUS_OK, STATUS_DIVERGED, STATUS_NONFINITE, STATUS_UNFINISHED = 0, 1, 2, 3
STATUS_NAMES = {STATUS_OK: "ok", STATUS_DIVERGED: "diverged", STATUS_NONFINITE: "non-finite",
                STATUS_UNFINISHED: "unfinished"}  # unfinished: the shared step ran out of max_steps
