"""Volume meshing after the polycube: tetrahedralization, volumetric polycube map, hex extraction."""
