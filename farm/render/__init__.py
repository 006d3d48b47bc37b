"""The render stage without bpy: pure geometry (bed, blanket placement, cloth checks,
coverage), the job's inputs handed to Blender, the scene plan, and compositing the
rendered blanket onto the source frames. Blender itself runs in ``blender_jobs/``."""
