# A disturbance bound this large gives a tube (half-width w_max / 0.5 = 10) wider than error_max.
name: bad_tube
constraints:
  error_max: [2.5, 2.5, 1.2]
tube:
  shape: ball
  w_max: 5.0
