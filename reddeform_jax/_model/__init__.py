"""The reduced model (nodes, widths, graph, binding) and the blend D(x)."""
