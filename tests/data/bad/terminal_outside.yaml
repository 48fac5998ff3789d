# With P = 0.5 I, e'Pe <= 50 reaches |e_i| = 10, far outside the tightened state set.
name: bad_terminal
gains:
  P: [0.5, 0.5, 0.5]
  terminal_level: 50
tube:
  w_max: 0.15
