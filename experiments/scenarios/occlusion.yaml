# Occlusion (the paper's Fig. 23 situation, issue 9): a spoil pile stands between the stereo camera and the dig
# area. The camera is on a low tripod at the side of the trench; the pile hides the near part of the pit from it,
# the pit's near wall hides the trench floor behind it, and during the digs the boom and the bucket pass through
# its view. Four digs side by side make one pit. experiments/scenarios/occlusion_opposite.yaml is the same run
# seen from the opposite side.
name: occlusion
seed: 9
terrain:
  material: natural_ground_1
piles:
  - {x: 1.95, y: -1.55, height: 0.50, radius: 0.68, material: soil}
digs:
  - {x: 2.05, y: -0.60, depth: 0.12, drag_length: 0.40}
  - {x: 2.05, y: -0.20, depth: 0.12, drag_length: 0.40}
  - {x: 2.05, y: 0.20, depth: 0.12, drag_length: 0.40}
  - {x: 2.05, y: 0.60, depth: 0.12, drag_length: 0.40}
dump: {x: 0.3, y: 1.9}
sensors:
  stereo:
    position: [1.90, -3.00, 0.70]
    look_at: [1.90, 0.00, -0.40]
  lidar: {enabled: false}
