"""The numerics of stages 1-4 (docs/method.md sections 2-5): reference, linearization, tube, MPC, controller."""
