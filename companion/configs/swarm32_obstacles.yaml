# 32 vehicles: a flat 4 x 8 grid (3 m spacing, 9 x 21 m) flying north through two moving
# spheres, a swarm that one 2-core machine can fly live only below real time (`flowswarm up
# swarm32_obstacles --zenoh router`; `--speed auto` picks the factor). Not from the paper: a load
# case for the live system, with Table 3's gains and sensing.
name: swarm32_obstacles
description: 32-vehicle grid through two moving obstacles (a load case for the live system).
vehicle: vehicles/quad_table2.yaml
model: point_mass
duration_s: 30.0
dt_s: 0.01
formation:
  shape: grid32
vehicles:
  count: 32
  start: formed
trajectory:
  kind: line
  start_m: [20.0, 5.0, 20.0]
  velocity_mps: [0.0, 1.5, 0.0]
guidance:
  # the paper's Algorithm 1 (section III reproduced; the live tests' margins were measured
  # with it); a scenario that names no preset flies flowswarm's own law
  preset: paper
  k_h: 0.3
  buffer_m: 1.0
  freestream: reference
  kp: 0.5
  kd: 1.2
  alpha: 1.0
  beta: 1.0
  gamma: 0.0
sensing:
  noise_std_m: 0.05
  rate_hz: 20.0
  kalman_filter: true
mission:
  takeoff_at_s: 1.0
  offboard_at_s: 5.0
  trajectory_at_s: 20.0
obstacles:
  - name: obstacle 1
    shape: sphere
    radius_m: 1.0
    position_m: [21.0, 40.0, 20.0]
    velocity_mps: [0.0, -0.75, 0.0]
  - name: obstacle 2
    shape: sphere
    radius_m: 1.0
    position_m: [40.0, 20.0, 20.0]
    velocity_mps: [-0.75, 0.0, 0.0]
