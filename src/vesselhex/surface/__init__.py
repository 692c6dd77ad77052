"""Surface input stage: read, repair, check, cap open ends (see caps.prepare_surface)."""
from vesselhex.surface.caps import Cap, PreparedSurface, boundary_loops, prepare_surface
from vesselhex.surface.read import read_surface

__all__ = ["Cap", "PreparedSurface", "boundary_loops", "prepare_surface", "read_surface"]
