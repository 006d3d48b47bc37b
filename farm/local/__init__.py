"""The one-machine run (``farm run`` / ``farm demo``): an embedded Redis, local
workers and the maintenance loop, all under one output root."""
