"""Mesh and handle-file input and output."""
