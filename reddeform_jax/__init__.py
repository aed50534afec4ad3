"""reddeform_jax: reduced deformable models in JAX (Chang 2007; Sumner et al. 2007;
Botsch et al. 2007)."""

# Importing the package loads none of its modules: each public name's module (listed in
# `__init__.pyi`, with the imports static tools read) is imported on the name's first use.
# A command line run that finds its program stored needs JAX and trimesh alone.
import lazy_loader

__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)

__version__ = "0.1.0"
