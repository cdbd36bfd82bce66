"""Per-vertex fields on meshes: activations, interpolation, zero sets and argmax regions
(``ops``), the exact cut along ``f_i = f_j`` (``cut``), evaluation (``evaluate``) and
initial fields (``init``)."""
