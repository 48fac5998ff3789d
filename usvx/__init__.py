"""usvx: declarative experiments for trajectory-linearization tube MPC of unmanned surface vessels.

The method, in the project's own words: docs/method.md. The pipeline, in the folder layout:
spec (files) -> experiment.build -> control (reference, linearization, tube, MPC) -> plant.
"""

__version__ = "0.1.0"
