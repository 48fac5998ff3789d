# The paper's scenario with the plant exported by usvx as a native FMU and stepped through fmpy
# (co-simulation at dt / substeps = 0.01 s). Export it first:
#   usvx export-fmu scenarios/paper.yaml --out build/fmu/paper_fmi2.fmu --fmi 2
name: paper_fmu
description: paper.yaml with its plant as an exported FMU (FMI 2.0 Co-Simulation).
constraints: {velocity_bounds_on: deviation}
tube: {shape: ball, w_max: 0.15}
plant:
  kind: fmu
  fmu: ../build/fmu/paper_fmi2.fmu
  interface: cs
  extra_outputs: [d_x, d_y, d_psi]
  pose_parameters: {x: x0, y: y0, psi: psi0}
output: {dir: runs/paper_fmu}
