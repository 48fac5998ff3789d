# Misspelled key 'lamda' (for 'Lambda') inside gains.
name: bad_nested_key
gains:
  Q: [1.0, 1.0, 1.0]
  R: [0.2, 0.2, 0.2]
  lamda: [-0.5, -0.5, -0.5]
