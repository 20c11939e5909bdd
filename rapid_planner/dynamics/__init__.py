"""Ego dynamics (a leaf package): vehicle parameters and the ego-state layout, the kinematic bicycle, the batched LQR
tracker and the two-stage tracking that unrolls them."""
