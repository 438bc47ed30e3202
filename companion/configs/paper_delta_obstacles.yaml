# Paper section III.C, Table 3: the 8-vehicle delta with two moving obstacles, noisy sensing and a
# constant-velocity Kalman filter. Obstacle values are Table 3's. The paper leaves the formation's
# size, start and trajectory out; chosen so the formation meets both obstacles: the delta (2.7 m
# spacing) flies north along x = 14 m at 20 m altitude at 1.5 m/s from y = 3 m. Obstacle 2 crosses
# its path from the east (y = 12 m) at t ~ 4-7 s; obstacle 1 meets it head-on at t ~ 15 s (y ~ 26 m).
# Time zero is the start of the trajectory (the formation is already formed; the live mission
# forms up first and starts this clock when it begins the trajectory).
name: paper_delta_obstacles
description: Table 3 - 8-vehicle delta, two moving obstacles, noisy sensing + Kalman filter.
vehicle: vehicles/quad_table2.yaml
model: point_mass
duration_s: 50.0      # chosen: both encounters, then ~25 s to re-form
dt_s: 0.01
formation:
  shape: delta8
vehicles:
  count: 8
  start: formed        # formed | random
trajectory:
  kind: line
  start_m: [14.0, 3.0, 20.0]
  velocity_mps: [0.0, 1.5, 0.0]
guidance:
  # the paper's Algorithm 1 (section III reproduced; the live tests' margins were measured
  # with it); a scenario that names no preset flies flowswarm's own law
  preset: paper
  k_h: 0.3          # Table 3
  buffer_m: 1.0     # Table 3 (epsilon)
  freestream: reference
  kp: 0.5
  kd: 1.2
  alpha: 1.0        # Table 3
  beta: 1.0         # Table 3
  gamma: 0.0        # Table 3
sensing:
  noise_std_m: 0.05 # section III (sigma_meas, read as a standard deviation)
  rate_hz: 20.0
  kalman_filter: true
mission:                # live runs (flowswarm up): mission time of each phase, s
  takeoff_at_s: 2.0
  offboard_at_s: 8.0    # form up over the take-off points, climbing to 20 m
  trajectory_at_s: 30.0 # the obstacles' clock starts here
  # land_at_s defaults to trajectory_at_s + duration_s
obstacles:
  - name: obstacle 1
    shape: sphere
    radius_m: 1.0                  # Table 3: R_d
    position_m: [14.0, 37.0, 20.0] # Table 3
    velocity_mps: [0.0, -0.75, 0.0]
  - name: obstacle 2
    shape: sphere
    radius_m: 1.0
    position_m: [16.0, 12.0, 20.0]
    velocity_mps: [-0.75, 0.0, 0.0]
