"""Weight families, the densities of their products (closed form and by quadrature)."""
