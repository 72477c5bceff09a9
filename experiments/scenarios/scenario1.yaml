# Paper Scenario 1 (Rasul et al. 2021, Fig. 14a/17a): five digs of about equal increments, side by side in
# one pit in natural ground, each the same depth and drag length.
name: scenario1
seed: 1
terrain:
  material: natural_ground_2
digs:
  - {x: 2.00, y: -0.60, depth: 0.08, drag_length: 0.40}
  - {x: 2.00, y: -0.30, depth: 0.08, drag_length: 0.40}
  - {x: 2.00, y: 0.00, depth: 0.08, drag_length: 0.40}
  - {x: 2.00, y: 0.30, depth: 0.08, drag_length: 0.40}
  - {x: 2.00, y: 0.60, depth: 0.08, drag_length: 0.40}
dump: {x: 0.3, y: 1.9}
