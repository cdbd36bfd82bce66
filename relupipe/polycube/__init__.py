"""Polycube labelings and maps: chart graph and validity (``charts``), graph-cut labeling
(``graphcut``), validity repair (``repair``), boundary straightening (``straighten``) and the
deformation onto a polycube (``deform``)."""
