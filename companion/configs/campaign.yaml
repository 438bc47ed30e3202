# Monte-Carlo campaign of the avoidance laws (python -m flowswarm_lab.campaign). Every law of
# companion.guidance.avoidance.AVOIDANCE_LAWS flies the same randomised encounters (same seeds,
# same sensing noise) plus the named adversarial cases. ENU (z up), SI units.
name: avoidance_campaign
# Gains (guidance section), vehicle file (mass, sensing cylinder) of this scenario, for every law
# alike; only LawGains.avoidance changes from law to law.
scenario: paper_delta_obstacles
model: point_mass            # sim_bridge.pointmass: the paper's model for its avoidance studies
seed: 20260515               # master seed -> per-encounter seeds (recorded in the output)
encounters: 1000             # randomised encounters per law (the named cases come on top)
duration_s: 25.0
# Guidance tick. The live companion runs Algorithm 1 at its setpoint period, 50 Hz
# (SetpointMapping.period_s = 0.02 s); the scenario files' point-mass runs use 0.01 s.
dt_s: 0.02
reference:
  speed_mps: 1.5             # straight line along +x (yaw 0), formation reference trajectory
  altitude_m: 20.0
formation_fraction: 0.3      # share of encounters flown by the 8-vehicle formation
formation_shape: delta8      # configs/formations.yaml
# Batching: many encounters flown as one swarm, each in its own cell of a grid this far apart
# (far beyond the 10 m sensing radius; the generator rejects an obstacle that could leave its cell).
grid_spacing_m: 200.0
chunk_encounters: 16         # encounters per batch (N x M pairs per tick stay small)
workers: 2
obstacles:
  count: [1, 4]              # inclusive
  speed_mps: [0.0, 3.0]
  # direction: azimuth uniform on the circle, elevation uniform in this range (deg)
  elevation_deg: [-15.0, 15.0]
  # closest approach (centre to centre) to the straight path of the target vehicle (the vehicle,
  # or a random formation member), at the encounter time, flying straight
  miss_distance_m: [0.0, 3.0]
  encounter_time_s: [8.0, 12.0]
  radius_m: [0.5, 2.0]       # sphere radius / largest semi-axis of an ellipsoid
  ellipsoid_fraction: 0.5
  semi_axis_ratio: [0.3, 1.0]  # the two other semi-axes of an ellipsoid: radius x U(ratio)
  # the bounding sphere starts at least this far outside every vehicle's sensing cylinder
  start_margin_m: 1.0
  max_tries: 500             # rejection sampling per obstacle
sensing:
  rate_hz: 20.0
  noise_std_m: [0.0, 0.1]    # per encounter, uniform; Gaussian on each detected centre
  # "vectorised": the ObstacleTracker model (constant-velocity KF, one track per id, coast
  # timeout) vectorised over every obstacle of a batch, checked against ObstacleTracker in
  # tests/test_campaign.py; "companion": one ObstacleTracker per encounter (literal, ~10x slower).
  tracker: vectorised
metrics:
  reform_threshold_m: 0.15   # formation re-formed: rigid-graph RMS error below this for good
  # joint success: no collision, no vehicle contact, no stall (a vehicle more than
  # stall_slot_error_m from its slot at the end) and every formation edge back within
  # success_edge_fraction of its length within success_within_s of the encounter's end
  success_edge_fraction: 0.10
  success_within_s: 8.0
  stall_slot_error_m: 1.0
  # the encounter ends (for the formation metrics) when every obstacle's bounding sphere plus
  # the buffer plus this margin has left every reference slot for good (straight-line geometry)
  encounter_end_margin_m: 1.0
# The tuning procedure (python -m flowswarm_lab.tuning, the same for every law): each law flies
# every grid point of Algorithm 1's shared tail gains on `encounters` drawn from `seed` (not the
# reported master seed) and keeps the point of best joint success, then 1st-percentile
# clearance (to the centimetre), then median re-form time. Point 1 is the scenario's own gains.
tuning:
  seed: 777
  encounters: 200
  grid:
    - {kp: 0.5, kd: 1.2, activity_decay_s: 2.0, avoid_kd: 0.0}
    - {kp: 1.0, kd: 2.0, activity_decay_s: 1.0, avoid_kd: 0.0}
    - {kp: 1.0, kd: 2.0, activity_decay_s: 1.0, avoid_kd: 2.0}
    - {kp: 1.0, kd: 2.0, activity_decay_s: 1.0, avoid_kd: 4.0}
    - {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 2.0}
    - {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 4.0}
# What the tuning chose per law (its output, pasted; a law not listed flies the scenario's
# gains). Tuning set: 200 encounters of seed 777 plus the named cases, 2026-12-22, on the 2-core
# AMD EPYC VM (15 min); its table is docs/tuning.md.
tuned:
  flowswarm: {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 4.0}
  flow: {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 4.0}
  flow_sphere: {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 2.0}
  none: {kp: 0.5, kd: 1.2, activity_decay_s: 2.0, avoid_kd: 0.0}
  apf: {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 4.0}
  orca: {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 4.0}
  cbf: {kp: 2.0, kd: 2.8, activity_decay_s: 1.0, avoid_kd: 4.0}
# Which encounter's trajectories to plot per law: "formation" (first formation encounter with at
# least two obstacles), "single", or an encounter index.
example: formation
# Flown in every campaign, single vehicle. Directions are relative to the direction of travel
# (+x): azimuth 180 deg comes head-on, 90 deg crosses from the right (-y) to the left (+y).
named_cases:
  - name: head_on_symmetric
    note: one sphere dead ahead, coming straight at the vehicle, exactly on its line, no noise
      (where a potential field stalls)
    kind: single
    seed: 1
    noise_std_m: 0.0
    obstacles:
      - {shape: sphere, radius_m: 1.0, speed_mps: 1.5, azimuth_deg: 180.0, elevation_deg: 0.0,
         miss_distance_m: 0.0, encounter_time_s: 10.0}
  - name: head_on_noisy
    note: the same geometry with the paper's 0.05 m detection noise (breaks the symmetry)
    kind: single
    seed: 4
    noise_std_m: 0.05
    obstacles:
      - {shape: sphere, radius_m: 1.0, speed_mps: 1.5, azimuth_deg: 180.0, elevation_deg: 0.0,
         miss_distance_m: 0.0, encounter_time_s: 10.0}
  - name: fast_crossing
    note: a non-reacting sphere crossing the path at 3 m/s, aimed at the vehicle (where ORCA's
      reciprocity assumption under-reacts)
    kind: single
    seed: 2
    noise_std_m: 0.05
    obstacles:
      - {shape: sphere, radius_m: 1.0, speed_mps: 3.0, azimuth_deg: 90.0, elevation_deg: 0.0,
         miss_distance_m: 0.0, encounter_time_s: 10.0}
  - name: stationary_on_path
    note: a stationary sphere on the path
    kind: single
    seed: 3
    noise_std_m: 0.05
    obstacles:
      - {shape: sphere, radius_m: 1.5, speed_mps: 0.0, azimuth_deg: 0.0, elevation_deg: 0.0,
         miss_distance_m: 0.0, encounter_time_s: 10.0}
