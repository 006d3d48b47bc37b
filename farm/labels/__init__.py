"""A video's per-frame ground truth, used alike by the worker (which writes it as
``labels.npz`` right after compositing) and by the export (which formats it).

- :mod:`~farm.labels.ground_truth`: the inputs (3DPW sequences, SMPL models, H36M
  regressor) and the camera-frame bodies evaluated from them;
- :mod:`~farm.labels.camera`: camera-frame SMPL parameters and pinhole projection;
- :mod:`~farm.labels.occlusion`: occlusion labels from the blanket mask;
- :mod:`~farm.labels.gt_check`: is the ground truth on the person (3DPW's 2D detections);
- :mod:`~farm.labels.compute`: all of it for one video, or read back;
- :mod:`~farm.labels.labels_file`: the ``labels.npz`` format.
"""
