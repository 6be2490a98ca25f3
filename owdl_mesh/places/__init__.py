"""Places (docs/design.md §2.1): the grid of place classes and classes-in-charge.

Import-light (numpy only).
"""

from owdl_mesh.places.grid import PlaceGrid, draw_classes_in_charge

__all__ = ["PlaceGrid", "draw_classes_in_charge"]
