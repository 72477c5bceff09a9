"""The bucket camera (DESIGN.md): the stereo camera's model on a post beside the swing path, ray-cast on the
same scene, which then holds the bucket's CAD mesh at its true pose and the free surface of its load.

It is triggered at each hold of a dig's show phase (sim.cycle) and publishes /bucket_cam/points, its left
image and camera_info, in its own optical frame on /tf_static. With each frame goes a truth note of the
bucket pose and loose volume that the scene held for it (truth.json, never the recording).
"""
from __future__ import annotations

import numpy as np

from perception.contract import BUCKET_CAM_FRAME, BUCKET_CAM_IMAGE, BUCKET_CAM_INFO, BUCKET_CAM_POINTS
from sim.recording import BucketShowNote
from sim.sensors.stereo import StereoSensor


class BucketCamSensor(StereoSensor):
    """A burst of bucket-camera frames after each trigger, the bucket in the scene."""
    frame, points_topic, image_topic, info_topic = BUCKET_CAM_FRAME, BUCKET_CAM_POINTS, BUCKET_CAM_IMAGE, BUCKET_CAM_INFO
    sees_bucket = True

    def trigger(self, kind: str, index: int, t: float) -> list:
        self.index = index
        return super().trigger(kind, index, t)

    def scene_key(self, world) -> tuple:
        R, p = world.ex.bucket_frame()
        load = world.tool.load
        mat = int(np.argmax(load)) if load.sum() > 0 else 0
        self.scene.place_bucket(R, p, world.tool.loose_volume(), mat)
        return super().scene_key(world) + (self.scene.bucket_version,)

    def read(self, world, t: float) -> list:
        msgs = super().read(world, t)
        R, p = self.scene.bucket_pose
        return msgs + [BucketShowNote(self.index, t, R.tolist(), p.tolist(), self.scene.bucket_load_m3)]
