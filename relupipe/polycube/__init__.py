"""Polycube labelings and maps: chart graph and validity (``charts``), graph-cut labeling
(``graphcut``), validity repair (``repair``, ``field_repair``), boundary straightening
(``straighten``), the deformation onto a polycube (``deform``), the target polycube of a
labeling (``target``), a foldover-free map onto it (``embed``) and the quality of a polycube map
(``quality``: flips, collapsed faces, self-intersections, distortion)."""
