# Default scenario: five digs side by side in natural ground in front of the machine, dumped to its left.
name: default
seed: 0
terrain:
  material: natural_ground_1
digs:
  - {x: 2.05, y: -0.80, depth: 0.10, drag_length: 0.40}
  - {x: 2.05, y: -0.40, depth: 0.10, drag_length: 0.40}
  - {x: 2.05, y: 0.00, depth: 0.10, drag_length: 0.40}
  - {x: 2.05, y: 0.40, depth: 0.10, drag_length: 0.40}
  - {x: 2.05, y: 0.80, depth: 0.10, drag_length: 0.40}
dump: {x: 0.3, y: 1.9}
