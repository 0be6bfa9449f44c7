"""Every command, one module each: its config's schema and a call into the library. The console
scripts (``cmde-train`` …) and ``python -m cmde.cli.<command>`` run them."""
