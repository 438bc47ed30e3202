# One more formation shape: a 3-D square pyramid of 5 (4 at the base, one 2 m above), flying
# east at 1.2 m/s through an ellipsoidal obstacle (4 x 1.5 x 1.5 m, yawed 30 deg) drifting
# north-west across its path. Chosen values; exact Lamb ellipsoid flow.
name: pyramid_obstacle
description: 5-vehicle square pyramid through a moving tilted ellipsoid.
vehicle: vehicles/quad_table2.yaml
model: quadcopter
duration_s: 40.0
dt_s: 0.01
formation:
  shape: square_pyramid5
vehicles:
  count: 5
  start: formed
trajectory:
  kind: line
  start_m: [0.0, 0.0, 12.0]
  velocity_mps: [1.2, 0.0, 0.0]
guidance:
  # flowswarm's own law (the preset of a scenario that names none; README, "flowswarm's own
  # law"): its gates, side choice, peers as doublets and tuned gains
  preset: flowswarm
  k_h: 0.3
  buffer_m: 1.0
  freestream: reference
sensing:
  noise_std_m: 0.05
  rate_hz: 20.0
  kalman_filter: true
setpoints:
  mode: position_velocity
mission:
  takeoff_at_s: 2.0
  offboard_at_s: 8.0
  trajectory_at_s: 25.0
obstacles:
  - name: ellipsoid
    shape: ellipsoid
    semi_axes_m: [4.0, 1.5, 1.5]
    yaw_pitch_roll_deg: [30.0, 0.0, 0.0]
    position_m: [24.0, -6.0, 12.0]
    velocity_mps: [-0.3, 0.3, 0.0]
