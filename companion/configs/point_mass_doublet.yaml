# Paper section III, Fig. "point mass trajectory over a moving doublet".
# The paper gives no numbers for this case; chosen: a 1.023 kg point mass cruising east at 1.5 m/s
# meets a sphere (R_d = 1 m, buffer 1 m) crossing its path northward at 0.5 m/s, timed so that the
# obstacle would hit the vehicle's undeflected path head-on-ish (miss distance 0.2 m).
name: point_mass_doublet
description: One point mass past a moving doublet (sphere).
vehicle: vehicles/quad_table2.yaml
model: point_mass
duration_s: 24.0
dt_s: 0.01
vehicles:
  initial_positions_m: [[-15.0, 0.0, 10.0]]
trajectory:
  kind: line
  start_m: [-15.0, 0.0, 10.0]
  velocity_mps: [1.5, 0.0, 0.0]
guidance:
  # the paper's Algorithm 1 (section III reproduced; the live tests' margins were measured
  # with it); a scenario that names no preset flies flowswarm's own law
  preset: paper
  # K_h = 0.3 (Table 3) is too soft for a point mass: it collides at 2 m/s (the README's
  # "What the paper gets wrong"); the point-mass cases use 3.0.
  k_h: 3.0
  buffer_m: 1.0
  freestream: reference          # reference | vehicle (Algorithm 1 literally)
  kp: 0.0                        # pure flow following: no slot/trajectory tracking force
  kd: 0.0
obstacles:
  - shape: sphere
    radius_m: 1.0
    position_m: [0.2, -5.0, 10.0]
    velocity_mps: [0.0, 0.5, 0.0]
