# mpc.horizon must be an integer.
name: bad_type
mpc:
  dt: 0.1
  horizon: "twenty"
  qp_solver: daqp
