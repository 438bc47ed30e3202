# Paper section III.B (VRB formation): 8 vehicles form a delta from arbitrary initial positions,
# hold it, and re-orient it. The paper gives no positions or times; chosen: random starts in a
# 16 x 16 x 4 m box (seed 7) around the centre, hover 20 s, yaw the formation 90 deg between
# t = 20 s and t = 35 s, then cruise north at 1 m/s.
name: delta_formup
description: 8-vehicle delta forming up from random starts and re-orienting, no obstacles.
vehicle: vehicles/quad_table2.yaml
model: point_mass
duration_s: 50.0
dt_s: 0.01
formation:
  shape: delta8
vehicles:
  count: 8
  random_start: {seed: 7, centre_m: [0.0, 0.0, 20.0], half_extent_m: [8.0, 8.0, 2.0]}
trajectory:
  kind: waypoints
  t0_s: 35.0                     # hover until 35 s, then cruise north
  waypoints_m: [[0.0, 0.0, 20.0], [0.0, 15.0, 20.0]]
  cruise_speed_mps: 1.0
  max_accel_mps2: 0.5
  # yaw (rad, ENU: 0 = east, pi/2 = north): hold 0, turn to north between 20 s and 35 s
  yaw_schedule: [[0.0, 0.0], [20.0, 0.0], [35.0, 1.5707963267948966]]
guidance:
  # the paper's Algorithm 1 (section III reproduced; the live tests' margins were measured
  # with it); a scenario that names no preset flies flowswarm's own law
  preset: paper
  k_h: 0.3
  buffer_m: 1.0
  freestream: reference
  kp: 0.5          # slot tracking, 1/s^2 per unit mass
  kd: 1.2          # 1/s
  alpha: 1.0
  beta: 1.0
  gamma: 0.0
mission:
  takeoff_at_s: 2.0
  offboard_at_s: 8.0
  trajectory_at_s: 20.0
obstacles: []
