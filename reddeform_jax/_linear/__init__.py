"""Linear algebra of the steps: block Jacobian, normal blocks, preconditioners, PCG."""
