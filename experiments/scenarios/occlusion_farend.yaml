# Occlusion with a deep trench (issue 9): a camera 0.35 m above the ground at the far end of the pit, looking
# back along it. Each trench is dug twice in place (about 0.28 m deep), so its near wall hides most of its
# floor, and the bucket overflows on every pass: the soil that fell back over its lowest pass lies where the
# camera cannot see it. The second trench is dug beside the first.
name: occlusion_farend
seed: 21
terrain:
  material: natural_ground_2
digs:
  - {x: 2.10, y: -0.20, depth: 0.14, drag_length: 0.40}
  - {x: 2.10, y: -0.20, depth: 0.14, drag_length: 0.40}
  - {x: 2.10, y: 0.22, depth: 0.14, drag_length: 0.40}
  - {x: 2.10, y: 0.22, depth: 0.14, drag_length: 0.40}
dump: {x: 0.3, y: 1.9}
sensors:
  stereo:
    position: [3.35, 0.10, -0.05]
    look_at: [1.80, 0.0, -0.55]
  lidar: {enabled: false}
