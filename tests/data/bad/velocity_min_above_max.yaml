# velocity_min[1] (v) is above velocity_max[1].
name: bad_velocity
constraints:
  error_max: [2.5, 2.5, 1.2]
  velocity_min: [-1.0, 4.0, -1.0]
  velocity_max: [6.0, 3.0, 1.0]
