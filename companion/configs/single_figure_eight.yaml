# Paper section III.A: one quadcopter on a figure-eight meets a stationary obstacle (1) and a
# moving one (2); R_d = 1 m. The paper gives no figure-eight or obstacle numbers; chosen: a
# lemniscate of Gerono 24 x 12 m at 10 m altitude, 60 s per lap (peak speed 1.8 m/s); obstacle 1
# sits on the path where the vehicle passes at t = 7.5 s; obstacle 2 drifts east at 0.5 m/s and
# reaches the path where the vehicle passes at t = 37.5 s. Noisy sensing and the Kalman filter.
name: single_figure_eight
description: One quadcopter on a figure-eight past a stationary and a moving obstacle.
vehicle: vehicles/quad_table2.yaml
model: quadcopter
duration_s: 60.0
dt_s: 0.01
vehicles:
  count: 1
  start: formed
trajectory:
  kind: figure_eight
  centre_m: [0.0, 0.0, 10.0]
  half_length_m: 12.0
  half_width_m: 6.0
  period_s: 60.0
guidance:
  # the paper's Algorithm 1 (section III reproduced; the live tests' margins were measured
  # with it); a scenario that names no preset flies flowswarm's own law
  preset: paper
  k_h: 1.0
  buffer_m: 1.0
  freestream: reference
  kp: 0.5
  kd: 1.2
sensing:
  noise_std_m: 0.05
  rate_hz: 20.0
  kalman_filter: true
setpoints:
  mode: position_velocity
mission:
  takeoff_at_s: 2.0
  offboard_at_s: 8.0
  trajectory_at_s: 20.0
obstacles:
  - name: obstacle 1 (stationary)
    shape: sphere
    radius_m: 1.0
    position_m: [8.49, 6.0, 10.0]
    velocity_mps: [0.0, 0.0, 0.0]
  - name: obstacle 2 (moving)
    shape: sphere
    radius_m: 1.0
    position_m: [-27.24, 6.0, 10.0]
    velocity_mps: [0.5, 0.0, 0.0]
