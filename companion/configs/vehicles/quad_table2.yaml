# Quadcopter of the paper, Table 2 ("Quadcopter and Simulation Specifications").
# SI units. Values the paper does not give are marked "chosen" with the reason.
name: quad_table2
gravity_mps2: 9.81
mass_kg: 1.023
arm_length_m: 0.2223
thrust_coefficient: 1.4865e-7      # k_T, N/(rad/s)^2
moment_coefficient: 2.9250e-9      # k_d, N*m/(rad/s)^2
inertia_kgm2: [0.0095, 0.0095, 0.0186]   # Ixx, Iyy, Izz (body axes)
# chosen: hover needs sqrt(m g / (4 k_T)) = 4,100 rad/s per motor (the paper gives no limit); a limit of
# 6,500 rad/s gives max thrust 4 * k_T * w^2 = 25.1 N = 2.5 x weight, a usual racer/utility margin.
motor_speed_max_radps: 6500.0
motor_speed_min_radps: 0.0
motor_time_constant_s: 0.02        # chosen: first-order motor lag typical of 10" props
linear_drag_coefficient: 0.1       # chosen: N/(m/s), isotropic linear drag
radius_m: 0.2223                   # collision radius of the vehicle (= arm length)
sensing:
  radius_m: 10.0                   # Table 2: 10 m in radius
  half_height_m: 3.0               # Table 2: +-3 m in height
  noise_std_m: 0.05                # section III: sigma_meas = 0.05 m (read as a std)
  rate_hz: 20.0
