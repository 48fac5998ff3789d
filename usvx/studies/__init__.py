"""Studies on top of experiments and sweeps (docs/method.md sections 4.5 and 6.6): `bench` (controller
and build timings), `calibrate` (a tube sized on the plant from its own runs), `identify` (the
velocity loop's M and D from step responses of the plant)."""
