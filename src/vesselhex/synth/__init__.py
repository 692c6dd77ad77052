"""Synthetic test geometries (deterministic, seeded)."""
from vesselhex.synth.dissection import Dissection, DissectionParams, generate_dissection, write_dissection

__all__ = ["Dissection", "DissectionParams", "generate_dissection", "write_dissection"]
