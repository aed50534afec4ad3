"""The deformation energies as pair moments."""
