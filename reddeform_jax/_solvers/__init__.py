"""One module per solver; each maps (problem, initial pose, options) to a raw result."""
