"""covpr: collaborative visual place recognition (CoVPR) indoors.

ResNet18 + NetVLAD place descriptors, the similarity-regularized fusion (SRF) of the CoVPR paper and its
baselines, training with hard-negative mining and recall@K evaluation on datasets in the on-disk format of
:mod:`covpr_sim.records` (whose docstring states the world, pose and image conventions once).

Importing this package is cheap: it pulls in neither torch nor the simulator's renderer; the submodules
(``covpr.models``, ``covpr.training``, ``covpr.evaluation``) import torch and faiss when used.
"""

__version__ = "0.1.0"
