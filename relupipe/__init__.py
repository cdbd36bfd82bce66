"""relupipe: activated vertex fields on meshes, shaped into polycube labelings."""

__version__ = "0.1.0"
