"""mapper: underwater 3D occupancy mapping from concurrent orthogonal imaging sonars.

The fusion method follows McConnell, Martin & Englot, "Fusing Concurrent Orthogonal
Wide-aperture Sonar Images for Dense Underwater 3D Reconstruction" (IROS 2020).
"""

__version__ = "0.1.0"
