"""cellctl: on-line cell controller for laser-vision dimensional inspection.

Layers along the data path (see ``docs/architecture.md``):
geometry -> alignment -> calibration -> evaluation; hardware only through ``drivers`` Protocols.
Millimetres and degrees at every interface; radians inside the code.
"""

__version__ = "0.1.0"
