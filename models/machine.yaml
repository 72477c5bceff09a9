# The machine: one source of truth for the linkage (KINEMATICS.md, shared/kinematics-params.yaml), the
# cylinders and hydraulics, the bucket profile and the masses. experiments/tools/build_models.py turns it
# into excavator.xml and meshes/bucket.stl; perception/kinematics.py reads it directly (a field machine
# ships this file without the MJCF).
# Pin coordinates in body frames: x along the body chord, y = CCW normal; 2D x -> MJCF x, 2D y -> MJCF z.
frame_convention: {x: forward, y: up, angles: CCW positive, origin: boom_foot_pin_F}
link_lengths: {L2_boom_FC: 1.400, L3_arm_CD: 0.800, L4_bucket_DT: 0.400, bucket_width: 0.381}
# boom foot pin F in the swing (house) frame, m: ahead of the swing axis, at world z = 0
boom_foot_in_house: [0.300, 0.000, 0.000]
pins:
  base:
    F: [0.000000, 0.000000]
    B: [0.000000, -0.175000]
  boom:
    F: [0.000000, 0.000000]
    C: [1.400000, 0.000000]
    G: [0.558890, 0.139347]
    H: [0.892790, 0.210093]
  arm:
    C: [0.000000, 0.000000]
    D: [0.800000, 0.000000]
    K: [-0.155030, 0.104569]
    N: [0.689000, 0.000000]
    L: [0.254333, 0.116469]
  side_link:
    N: [0.000000, 0.000000]
    M: [0.298000, 0.000000]
  bucket_link:
    M: [0.000000, 0.000000]
    Q: [0.249000, 0.000000]
  bucket:
    D: [0.000000, 0.000000]
    Q: [0.006280, 0.119836]
    T: [0.400000, 0.000000]
# pin-to-pin length = l0 + stroke (LVDT, 0 = fully retracted); bore/rod diameters in m; max_flow in m^3/s
cylinders:
# servo_kp (N/m) and servo_kv (N s/m): the valve's stroke servo, stiff against the load it moves
  boom: {from: base.B, to: boom.G, l0: 0.495, stroke_max: 0.250, bore: 0.070, rod: 0.040, max_flow: 4.667e-4, servo_kp: 4.0e+7, servo_kv: 2.0e+5}
  arm: {from: boom.H, to: arm.K, l0: 0.460, stroke_max: 0.260, bore: 0.065, rod: 0.035, max_flow: 4.0e-4, servo_kp: 2.0e+7, servo_kv: 1.5e+5}
  bucket: {from: arm.L, to: side_link.M, l0: 0.420, stroke_max: 0.290, bore: 0.050, rod: 0.030, max_flow: 3.0e-4, servo_kp: 5.0e+6, servo_kv: 5.0e+4}
joint_limits_deg: {boom: [-49.61, 58.84], arm: [-140.94, -41.08], bucket: [-151.36, -3.50]}
hydraulics:
  relief_pressure: 2.06e+7   # Pa, main relief: caps the cylinder force
  return_pressure: 3.0e+5    # Pa, back pressure on the passive side
  sensor_max_pressure: 2.5e+7  # Pa, pressure transducer full scale
  swing_speed_max: 0.6      # rad/s
  swing_torque_max: 6.0e+3   # N m
tip_edge: {center: bucket.T, lateral_half_width: 0.1905}
# Bucket cavity cross-section in the bucket frame (x along D->T, z = CCW normal), m, counter-clockwise.
# The first and last vertices lie on the strike plane (the open top); the rest is the shell.
bucket_profile:
  - [0.040, 0.000]
  - [0.030, 0.100]
  - [0.080, 0.190]
  - [0.160, 0.240]
  - [0.260, 0.220]
  - [0.340, 0.130]
  - [0.400, 0.000]
# rotor-like inertia (kg m^2) on the light four-bar links keeps the stiff bucket servo stable at a 1 ms step
link_armature: 1.0
masses_kg: {house: 550.0, boom: 55.0, arm: 30.0, bucket: 28.0, side_link: 2.0, bucket_link: 2.5}
