# Paper section III, Fig. "point mass trajectory over a moving ellipsoid".
# Not given in the paper; chosen: a triaxial ellipsoid (3 x 1.5 x 1 m semi-axes) yawed 30 deg and
# pitched 10 deg, drifting west at 0.4 m/s, across the path of a point mass cruising east at 1.5 m/s.
# Exact (Lamb) potential flow past the ellipsoid; the Rankine-body model is compared in tests.
name: point_mass_ellipsoid
description: One point mass past a moving, tilted triaxial ellipsoid.
vehicle: vehicles/quad_table2.yaml
model: point_mass
duration_s: 26.0
dt_s: 0.01
vehicles:
  initial_positions_m: [[-15.0, 0.3, 10.0]]
trajectory:
  kind: line
  start_m: [-15.0, 0.3, 10.0]
  velocity_mps: [1.5, 0.0, 0.0]
guidance:
  # the paper's Algorithm 1 (section III reproduced; the live tests' margins were measured
  # with it); a scenario that names no preset flies flowswarm's own law
  preset: paper
  k_h: 3.0
  buffer_m: 1.0
  freestream: reference
  ellipsoid_model: lamb          # lamb (exact) | rankine (paper's source-sink body)
  kp: 0.0
  kd: 0.0
obstacles:
  - shape: ellipsoid
    semi_axes_m: [3.0, 1.5, 1.0]
    yaw_pitch_roll_deg: [30.0, 10.0, 0.0]
    position_m: [4.0, 0.0, 10.0]
    velocity_mps: [-0.4, 0.0, 0.0]
