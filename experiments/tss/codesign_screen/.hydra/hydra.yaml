hydra:
  run:
    dir: /work/main/experiments/tss/codesign_screen
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: tsopt
    header: "tsopt: differentiable-physics optimization of nonlinear structural vibration\
      \ control\n(elastic pendulum, tuned mass damper, tethered satellite system);\
      \ the paper's controller,\nstructural and global concepts are one config choice.\
      \ Everything is a key=value override:\n\n  tsopt system=pendulum concept=global\
      \ optimizer=cmaes        one optimization run\n  tsopt experiment=pendulum_benchmark\
      \                         the paper's Table 4 study\n  tsopt -m concept=structural,global\
      \ optimizer=cmaes,lbfgsb   a sweep of 4 runs\n  tsopt experiment=pendulum_benchmark\
      \ resume=<run dir>        continue a killed run\n  tsopt --cfg job         \
      \                                    print the composed config\n  tsopt-gather\
      \ <multirun dir>                                 tabulate a sweep"
    footer: 'Other top-level keys: device (cpu, cuda), threads, progress, figures,
      plot_points,

      tight.rtol and tight.atol (the re-evaluation), resume, overwrite, checkpoint_every,

      start.kind (nominal, random) and start.seed (where every optimization starts).

      A run writes into outputs/<date>/<time>/ (hydra.run.dir=<dir> to choose it).

      README.md describes the results, tracking=mlflow and the Python API;

      tsopt --hydra-help shows Hydra''s own options.'
    template: '${hydra.help.header}


      == Config groups (group=choice; * marks the one in use) ==

      ${tsopt_groups:}


      ${hydra.help.footer}'
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: RUN
  searchpath: []
  callbacks:
    run_dir_check:
      _target_: tsopt.cli.RunDirCheck
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.run.dir=/work/main/experiments/tss/codesign_screen
    - hydra.mode=RUN
    task:
    - experiment=tss_codesign
    - benchmark.optimizers=[screen]
    - benchmark.concepts=[global]
  job:
    name: cli
    chdir: false
    override_dirname: benchmark.concepts=[global],benchmark.optimizers=[screen],experiment=tss_codesign
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: tsopt.conf
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/experiments/tss/codesign_screen
    choices:
      experiment: tss_codesign
      benchmark: benchmark_schema
      concept@benchmark.concept_configs.global: global
      concept@benchmark.concept_configs.structural: structural
      concept@benchmark.concept_configs.controller: controller
      optimizer@benchmark.optimizer_configs.screen: screen
      optimizer@benchmark.optimizer_configs.cmaes: cmaes
      optimizer@benchmark.optimizer_configs.lbfgsb: lbfgsb
      tracking: none
      solver: default
      sensitivity: forward
      optimizer: lbfgsb
      concept: global
      system: tss_codesign
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
