"""Geometry: rigid transforms, circle/plane constructions and the gantry installation-error model.

All coordinates in millimetres; rotations as 3x3 matrices; angles in radians in code.
"""
