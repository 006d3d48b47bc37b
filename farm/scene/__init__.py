"""The scene Blender builds, in plain numbers (no bpy): the bed and the blanket's
placement, the job's per-frame bodies and cameras, the scene plan, the cloth track a
simulation hands to its renders. Blender itself runs in ``blender_jobs/``."""
