"""vesselhex: fully hexahedral, block-structured, higher-order meshes of blood vessels.

Pipeline (data flows one way, each stage a module):
    skeleton -> implicit -> blocks -> mesh -> quality / io -> cli
"""
from vesselhex.errors import VesselhexError

__version__ = "0.1.0"
__all__ = ["VesselhexError", "__version__"]
