"""Small utilities every layer may use: child processes that die with their parent
(:mod:`~farm.util.child_process`) and JSON read with its error places kept
(:mod:`~farm.util.raw_json`)."""
