"""usvx: declarative experiments for trajectory-linearization tube MPC of unmanned surface vessels."""

__version__ = "0.1.0"
