"""The worlds of the closed loop, one module each; ``sim.registry`` names them."""
