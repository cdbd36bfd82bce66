"""Polycube construction: the target polycube of a labeling, a foldover-free map onto it, and
the quality measures of a polycube map (flips, collapsed faces, self-intersections, distortion)."""
