"""The recording and metrics contract shared by the twin and the field pipeline (DESIGN.md).

Topic names, frame ids, joint and cylinder order, the custom message definition, metrics keys and the
accuracy targets live here and nowhere else: `sim/` writes what this says, `pipeline/` reads it.
"""
from __future__ import annotations

from dataclasses import dataclass

# --- the machine's streams --------------------------------------------------------------------------
CYLINDERS = ("boom", "arm", "bucket")            # order of every per-cylinder array
CHAMBERS = ("head", "rod")
FORCE_INDEX_CYLINDER = "bucket"  # the 5D map's force index is this cylinder's net force (paper eq. 14)
JOINT_NAMES = ("swing", "boom_stroke", "arm_stroke", "bucket_stroke")  # /excavator/joint_states order
LINKS = ("house", "boom", "arm", "bucket")        # /tf children, parent first
HINGE_AXIS = (0.0, -1.0, 0.0)  # /tf: boom, arm and bucket turn about this axis of their parent (CCW in the boom plane)

# --- topics ------------------------------------------------------------------------------------------
JOINT_STATES = "/excavator/joint_states"
TF = "/tf"
TF_STATIC = "/tf_static"
DIG_EVENTS = "/events/dig"
STEREO_POINTS = "/stereo/points"
STEREO_IMAGE = "/stereo/left/image_raw"
STEREO_INFO = "/stereo/left/camera_info"
BUCKET_CAM_POINTS = "/bucket_cam/points"
BUCKET_CAM_IMAGE = "/bucket_cam/left/image_raw"
BUCKET_CAM_INFO = "/bucket_cam/left/camera_info"
LIDAR_POINTS = "/lidar/points"


def pressure_topic(cylinder: str, chamber: str) -> str:
    """Topic of one chamber's pressure transducer, e.g. /hydraulics/boom/head_pressure."""
    return f"/hydraulics/{cylinder}/{chamber}_pressure"


PRESSURE_TOPICS = {pressure_topic(c, s): (c, s) for c in CYLINDERS for s in CHAMBERS}
# each stream's ROS 2 message type (a field log's topic map is checked against its log's types)
_CLOUD, _IMAGE, _INFO, _TFM = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo",
                               "tf2_msgs/msg/TFMessage")
TOPIC_TYPES = {STEREO_POINTS: _CLOUD, BUCKET_CAM_POINTS: _CLOUD, LIDAR_POINTS: _CLOUD,
               JOINT_STATES: "sensor_msgs/msg/JointState", STEREO_IMAGE: _IMAGE, BUCKET_CAM_IMAGE: _IMAGE,
               STEREO_INFO: _INFO, BUCKET_CAM_INFO: _INFO, TF: _TFM, TF_STATIC: _TFM,
               **{t: "sensor_msgs/msg/FluidPressure" for t in PRESSURE_TOPICS}}

# --- frames ------------------------------------------------------------------------------------------
WORLD = "world"
STEREO_FRAME = "stereo_left_optical"
BUCKET_CAM_FRAME = "bucket_cam_left_optical"
LIDAR_FRAME = "lidar"
LIDAR_INTENSITY_REF = "lidar_intensity_ref_range_m"  # metadata: range (m) up to which intensity = rho cos(theta)


def cylinder_frame(cylinder: str) -> str:
    """Frame id of a cylinder's pressure messages."""
    return f"{cylinder}_cylinder"


# --- dig-cycle markers -------------------------------------------------------------------------------
DIG_EVENT_TYPE = "extwin_msgs/msg/DigEvent"
DIG_EVENT_DEF = """std_msgs/Header header
uint32 index
string phase
"""
REFERENCE = "reference"   # phase of the camera burst before the first dig
CAPTURE = "capture"       # phase of the camera burst after each dig
SHOW = "show"             # phase of each bucket-camera hold of a dig: the loaded bucket held in its view
METADATA = "extwin"       # name of the MCAP metadata record (scenario, seed, dig region, machine)

# --- metrics.json ------------------------------------------------------------------------------------
METRICS_KEYS = ("scenario", "seed", "digs", "calibration", "occlusion", "map5d", "timing_s")
DIG_KEYS = ("index", "ground_volume_m3", "ground_volume_truth_m3", "bank_volume_truth_m3",
            "ground_volume_sigma_m3", "coverage", "bucket_volume_m3", "bucket_volume_sigma_m3",
            "bucket_volume_truth_m3", "bucket_volume_accumulated_m3", "bucket_registration", "force_index_n", "contact_point", "material")


# --- accuracy targets --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """An accuracy target: |estimate - truth| <= max(rel * |truth|, abs)."""
    rel: float
    abs: float
    text: str

    def tolerance(self, truth: float) -> float:
        """Allowed absolute error at this truth value (same unit as truth)."""
        return max(self.rel * abs(truth), self.abs)

    def within(self, estimate: float, truth: float) -> bool:
        return abs(estimate - truth) <= self.tolerance(truth)


GROUND_VOLUME = Target(0.03, 0.002, "3 % or 0.002 m³, whichever is larger")
BUCKET_VOLUME = Target(0.05, 0.001, "5 % or 0.001 m³, whichever is larger")
CALIBRATED_GROUND_VOLUME = Target(0.05, 0.0, "5 %")
OCCLUDED_VOLUME = Target(0.0, 0.002, "0.002 m³")
TIP_NOISE_FREE_M = 1e-3
TIP_RMS_WITH_NOISE_M = 5e-3
BUCKET_POSE_ROTATION_DEG = 0.2       # bucket pose after registration to the CAD mesh
BUCKET_POSE_TRANSLATION_M = 2e-3
PAPER_CALIBRATION_OFFSET_M3 = 0.018  # the paper's Table 2: average ground - bucket offset
REGISTRATION_ROTATION_DEG = 0.1
REGISTRATION_TRANSLATION_M = 5e-3
