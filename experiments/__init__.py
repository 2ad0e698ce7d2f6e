"""Built-in experiments: one file per experiment, each defining ``EXPERIMENT = Experiment(...)``."""
