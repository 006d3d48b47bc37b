"""Where everything the farm writes lives, and how it gets there whole.

- :mod:`~farm.storage.layout`: a video's folder, its manifest (``meta.json``, the
  commit of a video) and promotion by rename;
- :mod:`~farm.storage.paths`: every path derived from an output root (the farm's own
  ``.farm/`` folder: embedded Redis, logs, work dirs);
- :mod:`~farm.storage.roots`: the output root's public names; its interface and
  locations (:mod:`~farm.storage.output_root`) and its backends, a path
  (:mod:`~farm.storage.local_root`) or an object store (:mod:`~farm.storage.object_root`);
- :mod:`~farm.storage.finished_videos`: the finished videos, found by their manifests;
- :mod:`~farm.storage.atomic`: files written by temp-and-rename.
"""
