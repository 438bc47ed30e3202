# Formation shapes as slot positions in the formation's local frame (x forward, y left, z up), m.
# The loader subtracts the centroid, so a formation's centre is its slots' mean.
delta8:
  # A flat delta (arrowhead) of 8: a leader, two rows of 2 and 3, and two wing tips.
  # Every vehicle at one altitude: the rigidity matrix is rank-deficient (tests/test_vrb.py).
  description: flat 8-vehicle delta, 2.7 m nearest-neighbour spacing
  slots_m:
    - [ 4.5,  0.0, 0.0]
    - [ 2.25,  1.5, 0.0]
    - [ 2.25, -1.5, 0.0]
    - [ 0.0,  3.0, 0.0]
    - [ 0.0,  0.0, 0.0]
    - [ 0.0, -3.0, 0.0]
    - [-2.25,  4.5, 0.0]
    - [-2.25, -4.5, 0.0]
square_pyramid5:
  description: 3-D square pyramid of 5 (4 at the base, one 2 m above)
  slots_m:
    - [ 2.0,  2.0, 0.0]
    - [ 2.0, -2.0, 0.0]
    - [-2.0, -2.0, 0.0]
    - [-2.0,  2.0, 0.0]
    - [ 0.0,  0.0, 2.0]
cube8:
  description: "3-D cube of 8, 3 m edges (not flat, so infinitesimally rigid with 3N-6 edges)"
  slots_m:
    - [ 1.5,  1.5, -1.5]
    - [ 1.5, -1.5, -1.5]
    - [-1.5, -1.5, -1.5]
    - [-1.5,  1.5, -1.5]
    - [ 1.5,  1.5,  1.5]
    - [ 1.5, -1.5,  1.5]
    - [-1.5, -1.5,  1.5]
    - [-1.5,  1.5,  1.5]
grid32:
  description: flat 4 x 8 grid of 32, 3 m spacing (rows across the direction of flight)
  slots_m:
    - [  4.5,  10.5, 0.0]
    - [  4.5,   7.5, 0.0]
    - [  4.5,   4.5, 0.0]
    - [  4.5,   1.5, 0.0]
    - [  4.5,  -1.5, 0.0]
    - [  4.5,  -4.5, 0.0]
    - [  4.5,  -7.5, 0.0]
    - [  4.5, -10.5, 0.0]
    - [  1.5,  10.5, 0.0]
    - [  1.5,   7.5, 0.0]
    - [  1.5,   4.5, 0.0]
    - [  1.5,   1.5, 0.0]
    - [  1.5,  -1.5, 0.0]
    - [  1.5,  -4.5, 0.0]
    - [  1.5,  -7.5, 0.0]
    - [  1.5, -10.5, 0.0]
    - [ -1.5,  10.5, 0.0]
    - [ -1.5,   7.5, 0.0]
    - [ -1.5,   4.5, 0.0]
    - [ -1.5,   1.5, 0.0]
    - [ -1.5,  -1.5, 0.0]
    - [ -1.5,  -4.5, 0.0]
    - [ -1.5,  -7.5, 0.0]
    - [ -1.5, -10.5, 0.0]
    - [ -4.5,  10.5, 0.0]
    - [ -4.5,   7.5, 0.0]
    - [ -4.5,   4.5, 0.0]
    - [ -4.5,   1.5, 0.0]
    - [ -4.5,  -1.5, 0.0]
    - [ -4.5,  -4.5, 0.0]
    - [ -4.5,  -7.5, 0.0]
    - [ -4.5, -10.5, 0.0]
