"""FMUs usvx writes (docs/method.md sections 7.1-7.3): `plant` (the plant as a native FMU, with
`model`, its equations as CasADi Functions, and `c/`, the FMI wrappers), `controller` (the tube MPC
as a Co-Simulation FMU) and `system` (the closed loop as OspSystemStructure.xml and SSP). Above
the experiment it exports; the FMU driver is usvx.fmi."""
