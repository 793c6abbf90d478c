"""Fusion core: camera observations of IREDs -> identified 3D robot positions.

``solver``: one IRED's position from several cameras' pixels and radiometric ranges;
``tracker``: constant-velocity tracks updated asynchronously by each camera;
``identity``: binding tracks to robots from their IRED on/off codes.
"""
