# The occlusion scenario (experiments/scenarios/occlusion.yaml: same seed, terrain, pile and digs, so the same
# soil evolution) with the stereo camera on the opposite side of the pit: the pile is behind the pit from here, so
# this camera sees the cells the pile hides from the first one (the paper's check of the rebuilt surface, Fig. 24).
name: occlusion_opposite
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
    position: [1.90, 3.00, 0.70]
    look_at: [1.90, 0.00, -0.40]
  lidar: {enabled: false}
