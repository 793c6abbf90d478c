"""space: a multi-camera intelligent-space positioning service.

Cameras find infrared LED (IRED) spots, measure each spot's pixel position and its
camera–IRED distance from grey levels (radiometry), and a fusion node turns the
observations into identified 3D robot positions.
"""

__version__ = "0.1.0"
