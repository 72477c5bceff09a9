# Paper Scenario 3 (Rasul et al. 2021, §6.2.3, Figs 19-20, Table 2): another five digs "with an inconsistent
# volume increment", at the same site (the same natural ground as Scenario 1). With Scenarios 1 and 2 it makes
# the extended data set of the ground-vs-bucket calibration; experiments/calibration.py fits on Scenarios 1+2
# and predicts this one's ground volume from its bucket volumes alone (out of sample).
name: scenario3
seed: 3
terrain:
  material: natural_ground_2
digs:
  - {x: 2.00, y: -0.65, depth: 0.06, drag_length: 0.35}
  - {x: 2.10, y: -0.25, depth: 0.12, drag_length: 0.45}
  - {x: 1.95, y: 0.15, depth: 0.04, drag_length: 0.30}
  - {x: 2.05, y: 0.55, depth: 0.10, drag_length: 0.40}
  - {x: 2.00, y: -0.65, depth: 0.07, drag_length: 0.30}
dump: {x: 0.3, y: 1.9}
