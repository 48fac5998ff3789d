# Bad indentation: 'dt' is indented deeper than 'horizon' (YAML syntax error on line 5).
name: bad_syntax
mpc:
  horizon: 20
   dt: 0.1
