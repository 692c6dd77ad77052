"""Implicit vessel surfaces behind one small protocol (see base.ImplicitSurface)."""
