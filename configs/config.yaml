# quavjax: the primary config. Groups select a variant (model=ideal_attitude, law=matrix,
# reference=hover, basis=grid, uncertainty=gains, integrator=rk4_fine, report=markdown);
# experiment=NAME picks a preset (paper, robustness, gain_conditions, bound_check, claims).
# Every key is typed by quavjax.app.schema (a structured config): params.* carry the field
# names of quavjax.paper_params().
defaults:
  - quavjax_schema
  - model: intermediary
  - law: scalar
  - reference: helix
  - basis: paper
  - uncertainty: paper
  - integrator: rk4
  - analysis: default
  - report: default
  - experiment: paper
  - optional sweep: null
  - _self_

hydra:
  job:
    name: quavjax
    chdir: false
  run:
    dir: outputs/${name}/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  job_logging:
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
        datefmt: '%H:%M:%S'
    loggers:
      jax:
        level: WARNING
      absl:
        level: WARNING
      matplotlib:
        level: WARNING
  help:
    app_name: quavjax
    header: |-
      quavjax: Monte Carlo robustness analysis of the adaptive NN backstepping quadrotor
      position controller (AIMS Mathematics 8(7) 16191-16207, 2023). Every run writes
      report.html, report.md and summary.json into its output folder.

        quavjax                                  the paper reproduction + a small Monte Carlo
        quavjax experiment=robustness mc.n_samples=20000 mc.seed=1
        quavjax experiment=bound_check precision=float64
        quavjax sweep=law_model                  a multirun from sweeps/ (law x model)
        quavjax --cfg job experiment=claims      print the composed config, run nothing
    footer: |-
      Keys: params.<field of quavjax.paper_params()>, integrator.dt, integrator.t_final,
      uncertainty.*, mc.n_samples, mc.seed, precision=float32|float64, jax.* (see
      quavjax/app/schema.py). Launchers: hydra/launcher=joblib | submitit_local | submitit_slurm.
  callbacks:
    gather:
      _target_: quavjax.app.callbacks.GatherCallback
