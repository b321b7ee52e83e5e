"""Where to listen and how to get there: registration, coronal projection, prior map, SPAR-GP BO, motion.

Determinism: Open3D parallelises its reductions (ICP, normals, FPFH) with OpenMP, whose thread
scheduling makes results differ in the last bits from run to run (measured: landmark coordinates
differing by 2e-13 m between identical calls), which breaks byte-for-byte replay of decisions. Open3D
offers no runtime switch and its OpenMP runtime is not visible to threadpoolctl, so the thread count
is fixed to 1 before Open3D is first imported. Registration stays within its time budget (measured
2.4 s vs 2.6 s per registration on this 2-core machine).
"""

import os as _os
import sys as _sys

if "open3d" not in _sys.modules:
    _os.environ["OMP_NUM_THREADS"] = "1"
