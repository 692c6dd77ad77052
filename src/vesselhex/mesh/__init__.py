"""High-order hexahedral meshes generated from block structures."""
from vesselhex.mesh.hexmesh import HexMesh

__all__ = ["HexMesh"]
