# Primary config: `tsopt` composes this; override groups on the command line, e.g.
#   tsopt system=pendulum concept=global optimizer=cmaes
#   tsopt experiment=pendulum_benchmark
defaults:
  - config_schema
  - system: pendulum
  - concept: global
  - optimizer: lbfgsb
  - sensitivity: forward
  - solver: default
  - tracking: none
  - experiment: null
  - _self_

hydra:
  job:
    chdir: false
  # the run (sweep) directory checked before Hydra creates it and logs into it: one line, no traceback
  callbacks:
    run_dir_check:
      _target_: tsopt.cli.RunDirCheck
  # `tsopt --help`; ${tsopt_groups:} is tsopt.cli._config_groups (Hydra's $APP_CONFIG_GROUPS
  # would list the internal *_schema entries too)
  help:
    app_name: tsopt
    header: |-
      tsopt: differentiable-physics optimization of nonlinear structural vibration control
      (elastic pendulum, tuned mass damper, tethered satellite system); the paper's controller,
      structural and global concepts are one config choice. Everything is a key=value override:

        tsopt system=pendulum concept=global optimizer=cmaes        one optimization run
        tsopt experiment=pendulum_benchmark                         the paper's Table 4 study
        tsopt -m concept=structural,global optimizer=cmaes,lbfgsb   a sweep of 4 runs
        tsopt experiment=pendulum_benchmark resume=<run dir>        continue a killed run
        tsopt --cfg job                                             print the composed config
        tsopt-gather <multirun dir>                                 tabulate a sweep
    footer: |-
      Other top-level keys: device (cpu, cuda), threads, progress, figures, plot_points,
      tight.rtol and tight.atol (the re-evaluation), resume, overwrite, checkpoint_every,
      start.kind (nominal, random) and start.seed (where every optimization starts).
      A run writes into outputs/<date>/<time>/ (hydra.run.dir=<dir> to choose it).
      README.md describes the results, tracking=mlflow and the Python API;
      tsopt --hydra-help shows Hydra's own options.
    template: |-
      ${hydra.help.header}

      == Config groups (group=choice; * marks the one in use) ==
      ${tsopt_groups:}

      ${hydra.help.footer}
