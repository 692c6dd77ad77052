"""Block structures: coarse hexahedral blocks built from the skeleton."""
from vesselhex.blocks.structure import BlockStructure, FACE_INTERIOR, FACE_WALL, FACE_CAP0, HEX_FACES

__all__ = ["BlockStructure", "FACE_INTERIOR", "FACE_WALL", "FACE_CAP0", "HEX_FACES"]
