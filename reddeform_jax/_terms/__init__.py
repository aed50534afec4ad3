"""Point terms of the least-squares problem: the handles."""
