# Paper Scenario 2 (Rasul et al. 2021, Fig. 14b/17b): five digs with non-uniform increments: depths and
# drag lengths vary, and the fourth dig goes back into the first one's trench. At the same site as Scenarios 1
# and 3 (the paper's three scenarios share one test bed): the ground-vs-bucket calibration is a property of a
# site's material, and experiments/calibration.py fits it on Scenarios 1+2 to predict Scenario 3.
name: scenario2
seed: 2
terrain:
  material: natural_ground_2
digs:
  - {x: 2.05, y: -0.45, depth: 0.05, drag_length: 0.30}
  - {x: 2.10, y: 0.00, depth: 0.13, drag_length: 0.45}
  - {x: 1.95, y: 0.45, depth: 0.04, drag_length: 0.25}
  - {x: 2.05, y: -0.45, depth: 0.09, drag_length: 0.35}
  - {x: 2.15, y: 0.50, depth: 0.11, drag_length: 0.50}
dump: {x: 0.3, y: 1.9}
