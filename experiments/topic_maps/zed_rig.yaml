# A field rig's topic and frame map for `extwin monitor LOG --topics experiments/topic_maps/zed_rig.yaml`
# (pipeline.logs.TopicMap): a ZED 2i ground camera, a VLP-16, LVDT/pressure transducers through a CAN bridge.
# Topic names are examples of a ZED wrapper and Velodyne driver; replace the rig-specific ones with your log's
# (`ros2 bag info LOG` lists them; extwin names any absent one, with the log's topics, and exits 2).
topics:
  stereo_points: /zed/zed_node/point_cloud/cloud_registered
  stereo_info: /zed/zed_node/left/camera_info
  joint_states: /rig/joint_states
  pressures:
    boom/head: /rig/hydraulics/boom/head_pressure
    boom/rod: /rig/hydraulics/boom/rod_pressure
    arm/head: /rig/hydraulics/arm/head_pressure
    arm/rod: /rig/hydraulics/arm/rod_pressure
    bucket/head: /rig/hydraulics/bucket/head_pressure
    bucket/rod: /rig/hydraulics/bucket/rod_pressure
  lidar_points: /velodyne_points
  tf_static: /tf_static
  # bucket_cam_points: /bucket_zed/zed_node/point_cloud/cloud_registered
  # dig_events: /events/dig
frames:
  zed_left_camera_frame_optical: stereo_left_optical   # the ZED's optical frame -> the contract's
  velodyne: lidar
joints:
  kind: angles        # joint angles in rad (perception.kinematics' convention); `strokes`: LVDT strokes in m
  swing: swing_joint
  boom: boom_joint
  arm: arm_joint
  bucket: bucket_joint
