"""The plants: robot dynamics (the only Pinocchio user) and the devices built on them."""
