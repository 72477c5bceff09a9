# The ground-volume error against the stereo camera's disparity noise, over two seeds (6 runs of one dig each,
# LiDAR and bucket camera off to keep each run short):  extwin sweep experiments/sweeps/stereo_noise.yaml
name: stereo_noise
base: default
fixed:
  digs: [{x: 2.05, y: 0.0, depth: 0.10, drag_length: 0.40}]
  sensors.lidar.enabled: false
  sensors.bucket_cam.enabled: false
grid:
  sensors.stereo.disparity_sigma_px: [0.1, 0.2, 0.4]
seeds: [0, 1]
