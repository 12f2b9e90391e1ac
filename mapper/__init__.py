"""mapper: underwater 3D occupancy mapping from concurrent orthogonal imaging sonars.

The fusion method follows McConnell, Martin & Englot, "Fusing Concurrent Orthogonal
Wide-aperture Sonar Images for Dense Underwater 3D Reconstruction" (IROS 2020).
"""

import os

__version__ = "0.1.0"

# numba reads its threading layer's priority when it is first imported, and several of the
# project's modules import it: set here, before any of them. OpenMP, then numba's own
# pool; never an outdated TBB, which only warns (on every command) and falls through.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")
