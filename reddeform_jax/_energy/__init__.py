"""The deformation energies as pair moments: one class per energy, the strings aliases."""
