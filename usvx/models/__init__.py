"""Problem description: the vessel's kinematics, disturbances and commands."""
