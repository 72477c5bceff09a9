# The paper's 5D-map experiment (Rasul et al. 2021, Fig. 10, Table 3): six 0.55 m x 0.6 m segments (x by y), one dig
# each. Far row: the three dumped materials, a 0.20 m layer on top of the ground, dug at the surface
# (0.07 m mean drag depth, inside the layer). Near row: the natural grounds, in the paper's order of depth
# (NG1 0.55 < NG3 0.58 < NG2 0.65 m there; a 0.4 m bucket here digs 0.065 < 0.072 < 0.078 m). The depths and
# the materials' cohesions put the force indices at Table 3's values (experiments/FORCE_CALIBRATION.md).
# A 0.20 m gap between the rows keeps each dig's bucket inside its own segment. The bucket camera is off:
# the force index and the map need the ground sensors only.
name: scenario5d
seed: 5
terrain:
  material: natural_ground_1
  segments:
    - {material: sand,              x: [1.95, 2.50], y: [-0.95, -0.35], thickness: 0.20}
    - {material: sand_soil_mixture, x: [1.95, 2.50], y: [-0.30, 0.30],  thickness: 0.20}
    - {material: soil,              x: [1.95, 2.50], y: [0.35, 0.95],   thickness: 0.20}
    - {material: natural_ground_1,  x: [1.10, 1.70], y: [-0.95, -0.35]}
    - {material: natural_ground_2,  x: [1.10, 1.70], y: [-0.30, 0.30]}
    - {material: natural_ground_3,  x: [1.10, 1.70], y: [0.35, 0.95]}
digs:
  - {x: 2.30, y: -0.65, depth: 0.07, drag_length: 0.30}
  - {x: 2.30, y: 0.00,  depth: 0.07, drag_length: 0.30}
  - {x: 2.30, y: 0.65,  depth: 0.07, drag_length: 0.30}
  - {x: 1.60, y: -0.65, depth: 0.065, drag_length: 0.30}
  - {x: 1.60, y: 0.00,  depth: 0.078, drag_length: 0.30}
  - {x: 1.60, y: 0.65,  depth: 0.072, drag_length: 0.30}
dump: {x: 0.3, y: 1.9}
sensors:
  bucket_cam: {enabled: false}
