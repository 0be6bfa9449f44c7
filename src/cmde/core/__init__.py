"""The bottom layer: cmde's errors (:mod:`~cmde.core.errors`), camera geometry
(:mod:`~cmde.core.geometry`) and the process's allocator settings (:mod:`~cmde.core.allocator`)."""
