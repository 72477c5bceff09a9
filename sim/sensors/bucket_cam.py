"""The bucket camera (DESIGN.md): the stereo camera's model on a post beside the swing path, or on the arm,
ray-cast on the same scene, which holds the bucket's CAD mesh at its true pose and the free surface of its
load (and, with the machine in view, the rest of the machine: the arm and the bucket's linkage can hide part
of the bucket).

It is triggered at each hold of a dig's show phase (sim.cycle) and publishes /bucket_cam/points, its left
image and camera_info, in its own optical frame: on /tf_static under `world` (the post), or under the arm
link (mount 'arm'), whose pose a reader takes from the link chain on /tf. An arm-mounted camera renders from
the arm's true pose at each frame. With each frame goes a truth note of the bucket pose and loose volume that
the scene held for it (truth.json, never the recording).
"""
from __future__ import annotations

import numpy as np

from perception.contract import BUCKET_CAM_FRAME, BUCKET_CAM_IMAGE, BUCKET_CAM_INFO, BUCKET_CAM_POINTS, LINKS
from sim.frames import optical_frame, quat_from_matrix
from sim.recording import BucketShowNote
from sim.sensors.stereo import StereoSensor

ARM_LINK = LINKS[2]  # the /tf child (and MJCF body) an arm-mounted camera rides on


class BucketCamSensor(StereoSensor):
    """A burst of bucket-camera frames after each trigger, the bucket (always) and the machine (where the scene
    holds it) in view."""
    frame, points_topic, image_topic, info_topic = BUCKET_CAM_FRAME, BUCKET_CAM_POINTS, BUCKET_CAM_IMAGE, BUCKET_CAM_INFO

    def __init__(self, cfg, scene, rng: np.random.Generator, tick: float):
        super().__init__(cfg, scene, rng, tick, sees_bodies=True)

    @property
    def on_arm(self) -> bool:
        return self.cam.cfg.mount == "arm"

    def static_transforms(self) -> list:
        c = self.cam.cfg
        if not self.on_arm:
            return super().static_transforms()
        R = optical_frame(c.arm_position, c.arm_look_at, c.roll_deg)
        return [(ARM_LINK, self.frame, np.asarray(c.arm_position, float), quat_from_matrix(R))]

    def trigger(self, kind: str, index: int, t: float, world=None) -> list:
        """Start a burst at a show hold (see StereoSensor.trigger)."""
        self.index = index
        return super().trigger(kind, index, t, world)

    def arm_pose(self, world) -> tuple[np.ndarray, np.ndarray]:
        """(R world <- optical, position m) of the arm-mounted camera from the arm body's true pose."""
        c = self.cam.cfg
        b = world.ex.body[ARM_LINK]
        Ra, pa = world.ex.data.xmat[b].reshape(3, 3), world.ex.data.xpos[b]
        Rm = optical_frame(c.arm_position, c.arm_look_at, c.roll_deg)
        return Ra @ Rm, Ra @ np.asarray(c.arm_position, float) + pa

    def scene_key(self, world) -> tuple:
        """The ground's and the bodies' versions and, on the arm, the camera's pose."""
        key = super().scene_key(world)
        if self.on_arm:  # the camera rides on the arm: render anew where the arm moved (0.1 mm, as the bucket)
            self.pose = self.arm_pose(world)
            key += (tuple(np.round(self.pose[1], 4)), tuple(np.round(self.pose[0].ravel(), 4)))
        return key

    def read(self, world, t: float) -> list:
        msgs = super().read(world, t)
        R, p = self.scene.bucket_pose
        return msgs + [BucketShowNote(self.index, t, R.tolist(), p.tolist(), self.scene.bucket_load_m3)]
