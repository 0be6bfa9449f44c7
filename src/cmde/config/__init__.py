"""How a command runs: Hydra's entry point with cmde's checks, run folders and errors
(:mod:`~cmde.config.runner`) and the typed checks of every config key (:mod:`~cmde.config.schema`).
The YAML files themselves are the package's ``conf/``."""
