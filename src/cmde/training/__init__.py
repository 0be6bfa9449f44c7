"""Training: the LightningModules (:mod:`~cmde.training.depth_module`,
:mod:`~cmde.training.stereo_module`), the losses, the optimiser schedule, exact resume, the
confidence head's post-hoc calibration, the derived data a run needs (sidecars, the rendered
benchmark: :mod:`~cmde.training.derived_data`) and the prior (:mod:`~cmde.training.prior`)."""
