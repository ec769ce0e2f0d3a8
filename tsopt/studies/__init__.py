"""The run layer: a composed config run as a study (:func:`run`), its run directory, checkpoints
and signals, the report and figures of its results, and the records of runs (history, provenance,
MLflow, gathering a sweep).

- :mod:`~tsopt.studies.run`: ``run(cfg)``, what the command line calls;
- :mod:`~tsopt.studies.rundir`: the run-directory lock, config hash, data-only checkpoints;
- :mod:`~tsopt.studies.termination`: SIGTERM and Ctrl-C as a clean end of a run;
- :mod:`~tsopt.studies.report`, :mod:`~tsopt.studies.plots`: results.md and figures;
- :mod:`~tsopt.studies.logs`: progress messages of the Python API;
- :mod:`~tsopt.studies.tracking`: run records, MLflow, ``tsopt-gather``.
"""
