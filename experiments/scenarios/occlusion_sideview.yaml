# A trench dug three times in place (about 0.3 m deep), seen from the side by a camera 1.8 m above the ground
# (issue 9). Its far wall faces the camera and is imaged densely; the range noise throws its points past its
# top onto the rim behind it, which reads low (MonitorConfig.rim_check); its near wall hides part of its floor.
name: occlusion_sideview
seed: 23
terrain:
  material: natural_ground_3
  ground_z: -0.4
digs:
  - {x: 2.00, y: 0.10, depth: 0.12, drag_length: 0.40}
  - {x: 2.00, y: 0.10, depth: 0.12, drag_length: 0.40}
  - {x: 2.00, y: 0.10, depth: 0.11, drag_length: 0.40}
dump: {x: 0.3, y: 1.9}
sensors:
  stereo:
    position: [3.0, -3.1, 1.4]
    look_at: [1.8, 0.1, -0.4]
  lidar: {enabled: false}
  bucket_cam: {enabled: false}
