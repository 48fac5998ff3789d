# Misspelled top-level key 'vesel' (for 'vessel').
name: bad_top_key
vesel:
  initial_pose: [0.0, 0.0, 0.0]
